# navagent-gpu in a container: the release binary, Mesa's lavapipe (Vulkan on the CPU, so the
# image runs anywhere) and the default model, fetched at build time so pods need no network.
# On NVIDIA GPUs: run with the NVIDIA container toolkit (`docker run --gpus all`, or the
# Kubernetes device plugin); NVIDIA_DRIVER_CAPABILITIES below includes `graphics`, which makes
# the toolkit mount the driver's Vulkan ICD, and the engine then prefers the GPU over
# lavapipe (`navagent-gpu info` lists both). README, "Sweeps on a cluster".
# The RUN steps are the README's build steps (tests/deploy.rs compares them).
#
#   docker build -t navagent-gpu .
#   docker run --rm navagent-gpu run --agent gold
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked

FROM debian:bookworm-slim
RUN apt-get update && \
    apt-get install -y --no-install-recommends mesa-vulkan-drivers libvulkan1 python3 python3-pip ca-certificates && \
    rm -rf /var/lib/apt/lists/*
WORKDIR /opt/navagent-gpu
COPY --from=build /src/target/release/navagent-gpu /usr/local/bin/navagent-gpu
COPY weights/*.sh weights/
RUN bash weights/fetch_smollm2.sh
ENV NVIDIA_DRIVER_CAPABILITIES=compute,utility,graphics
ENTRYPOINT ["navagent-gpu"]
