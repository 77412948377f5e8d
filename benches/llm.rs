//! `cargo bench --bench llm`: SmolLM2-135M-Instruct Q4_1 (weights/fetch_smollm2.sh) through
//! the engine: prefill tokens/s on a 344-token prompt, decode tokens/s for one sequence and
//! for a batch of 8, and the bytes a decode step reads with the bandwidth that implies.
//! One JSON object per line. Wall time and process CPU time are both given: on a shared
//! machine the CPU time is the steadier figure. With NAVAGENT_PROFILE=1 each decode case also
//! prints device time per kernel to stderr (timed dispatches are slower: read the split).
//! Each decode case gives the device buffers and textures created per decode step (the
//! 16-token prompts' prefill and the caches included, spread over the steps).
use std::time::Instant;

use navagent_gpu::bench::{load_bench_smollm2, process_cpu_secs};
use navagent_gpu::gpu::format_kernel_times;
use navagent_gpu::model::llama::{GenerateOptions, LogitRows, SeqInput};

const PROMPT_TOKENS: usize = 344;
const DECODE_STEPS: usize = 32;

fn main() {
    // First, before any thread: the Vulkan loader reads the variable it sets.
    navagent_gpu::gpu::quiet_headless_vulkan_layers();
    let (gpu, model) = load_bench_smollm2();
    let adapter = format!("{} ({:?})", gpu.info.name, gpu.info.backend);
    let tok = model.tokenizer.as_ref().unwrap();
    let text =
        "Go straight to the intersection with the red awning, turn left, pass two blocks of \
                brownstones and stop at the corner where a blue mailbox stands beside the bakery. ";
    let mut ids = tok.encode(&text.repeat(20)).unwrap();
    ids.truncate(PROMPT_TOKENS);
    let c = &model.config;
    let line = |case: &str, tokens: usize, wall: f64, cpu: f64, extra: String| {
        println!(
            "{{\"case\":\"{case}\",\"adapter\":\"{adapter}\",\"tokens\":{tokens},\"seconds\":{wall:.4},\
             \"tokens_per_s\":{:.2},\"cpu_seconds\":{cpu:.3},\"tokens_per_cpu_s\":{:.2}{extra}}}",
            tokens as f64 / wall,
            tokens as f64 / cpu.max(1e-9)
        )
    };

    // Prefill: the whole prompt in one forward pass (best of 2, after a warm-up that compiles).
    let mut best = (f64::INFINITY, 0.0);
    for rep in 0..3 {
        let mut cache = model.new_cache(1, PROMPT_TOKENS).unwrap();
        let (t, c0) = (Instant::now(), process_cpu_secs());
        model
            .forward(&mut cache, &[SeqInput::tokens(&ids)], LogitRows::Last, None)
            .unwrap();
        let (wall, cpu) = (t.elapsed().as_secs_f64(), process_cpu_secs() - c0);
        if rep > 0 && wall < best.0 {
            best = (wall, cpu);
        }
    }
    line("prefill_344", ids.len(), best.0, best.1, String::new());

    // Decode: 1 and 8 sequences after 16-token prompts, DECODE_STEPS steps each.
    let weights = model.weight_bytes_per_token();
    for batch in [1usize, 8] {
        let prompts: Vec<Vec<u32>> = (0..batch)
            .map(|b| ids[b * 16..b * 16 + 16].to_vec())
            .collect();
        let opts = GenerateOptions {
            max_tokens: DECODE_STEPS + 1,
            stop: vec![u32::MAX],
            ..Default::default()
        };
        model
            .generate_batch(
                &prompts,
                &GenerateOptions {
                    max_tokens: 2,
                    ..opts.clone()
                },
            )
            .unwrap();
        gpu.kernel_times(true);
        let c0 = process_cpu_secs();
        let made_before = gpu.allocation_stats();
        let outs = model.generate_batch(&prompts, &opts).unwrap();
        let cpu = process_cpu_secs() - c0 - 0.0;
        let made = gpu.allocation_stats().since(&made_before);
        if gpu.is_profiling() {
            eprintln!("decode batch {batch}, device time per kernel (NAVAGENT_PROFILE=1):");
            eprint!("{}", format_kernel_times(&gpu.kernel_times(true)));
        }
        let g = &outs[0];
        // Bytes one decode step reads: every weight once (shared by the batch), plus each
        // sequence's KV cache (mean length over the run) and its activations (small).
        let mean_len = 16 + DECODE_STEPS / 2;
        let kv = (2 * c.n_layers * mean_len * c.kv_dim() * 4 * batch) as u64;
        let step_bytes = weights + kv;
        let step_secs = g.decode_secs / g.decode_steps as f64;
        line(
            &format!("decode_batch{batch}"),
            batch * g.decode_steps,
            g.decode_secs,
            cpu * g.decode_secs / (g.decode_secs + g.prefill_secs),
            format!(
                ",\"bytes_per_step\":{step_bytes},\"weight_bytes\":{weights},\"gb_per_s\":{:.2},\
                 \"buffers_per_step\":{:.1},\"textures_per_step\":{:.1}",
                step_bytes as f64 / step_secs / 1e9,
                made.buffers_created as f64 / g.decode_steps as f64,
                made.textures_created as f64 / g.decode_steps as f64
            ),
        );
    }
}
