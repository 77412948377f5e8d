#!/usr/bin/env bash
# Fetch every real pretrained model the project uses (each script is idempotent and checks
# sha256): SmolLM2-135M-Instruct Q4_1, all-MiniLM-L6-v2, EfficientNet-Lite0, and the test photos (scikit-image, ultralytics).
set -euo pipefail
cd "$(dirname "$0")"
for script in fetch_smollm2.sh fetch_minilm.sh fetch_efficientnet.sh fetch_test_images.sh; do
    bash "$script"
done
