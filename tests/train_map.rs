//! Training the map encoder + projector with the adapters on the tiny LLaMA and real gold
//! episodes: both loss terms fall, a resumed run repeats an uninterrupted one bit for bit
//! (the encoder and its Adam moments are in the checkpoint), and the whole chain (encoder →
//! prefix rows of the LLM input → LLM loss, plus the map loss) has the gradient its first-order
//! change says: a step along the gradient (read off the first Adam moment of a zero-lr step)
//! changes the loss by ε·‖g‖².
mod common;

use common::training::{sample_episodes, tiny_llama};

use navagent_gpu::gpu::Variant;
use navagent_gpu::model::llama::training::Projection;
use navagent_gpu::train::{ActionWeighting, AdapterSpec, MapOptions, TrainOptions, Trainer};

fn options(lr: f32) -> TrainOptions {
    TrainOptions {
        adapter: AdapterSpec {
            rank: 4,
            alpha: 8.0,
            dropout: 0.0,
            targets: vec![Projection::Q, Projection::V],
            layers: 1..2,
        },
        lr,
        min_lr: 0.0,
        warmup_steps: 1,
        epochs: 3,
        max_steps: None,
        batch_size: 2,
        weight_decay: 0.0,
        max_grad_norm: 1e9,
        seed: 3,
        map: Some(MapOptions::default()),
        action_weighting: ActionWeighting::None,
    }
}

fn encoder_bits(t: &Trainer) -> Vec<u32> {
    let gpu = &t.llm().gpu;
    let enc = &t.map.as_ref().unwrap().encoder;
    enc.parameters()
        .iter()
        .flat_map(|(_, p)| p.read_f32(gpu).unwrap())
        .map(f32::to_bits)
        .collect()
}

#[test]
fn gold_maps_line_up_with_the_map_slots_and_grow() {
    let m = tiny_llama(Variant::Register);
    for ex in sample_episodes(&m, 6, 2).1 {
        assert_eq!(ex.maps.len(), ex.sequence.map_slots.len(), "{}", ex.id);
        assert_eq!(ex.maps.len(), ex.sequence.actions.len(), "{}", ex.id);
        let nodes: Vec<usize> = ex.maps.iter().map(|s| s.row_ptr.len() - 1).collect();
        assert!(
            nodes.windows(2).all(|w| w[0] <= w[1]),
            "{}: {nodes:?}",
            ex.id
        );
        assert!(
            nodes[nodes.len() - 1] > nodes[0],
            "{}: the map never grew",
            ex.id
        );
        for s in &ex.maps {
            // Every seen link is a street link: A_S ⊆ A_C.
            for i in 0..s.row_ptr.len() - 1 {
                let built = &s.col[s.row_ptr[i] as usize..s.row_ptr[i + 1] as usize];
                let all = &s.complete_col
                    [s.complete_row_ptr[i] as usize..s.complete_row_ptr[i + 1] as usize];
                assert!(built.iter().all(|j| all.contains(j)), "{}", ex.id);
            }
        }
    }
}

#[test]
fn both_terms_fall_and_a_resumed_run_repeats_the_uninterrupted_one() {
    let m = tiny_llama(Variant::Register);
    let (_, ex) = sample_episodes(&m, 4, 2);
    let mut t = Trainer::new(&m, options(2e-2), ex.len(), None).unwrap();
    let logs: Vec<_> = (0..t.total_steps())
        .map(|_| t.train_step(&ex).unwrap())
        .collect();
    let first = (&logs[0], &logs[1]);
    let last = (&logs[4], &logs[5]);
    let mean = |a: f64, b: f64| (a + b) / 2.0;
    eprintln!("{logs:#?}");
    assert!(
        mean(last.0.map_loss, last.1.map_loss) < 0.8 * mean(first.0.map_loss, first.1.map_loss),
        "the map loss did not fall (seen 0.87 -> 0.50)"
    );
    assert!(
        // q, v on one layer of the tiny model move its loss less than the map's (seen 0.87).
        mean(last.0.lm_loss, last.1.lm_loss) < 0.92 * mean(first.0.lm_loss, first.1.lm_loss),
        "the LM loss did not fall"
    );
    for l in &logs {
        let want = 0.5 * l.lm_loss + 0.5 * l.map_loss;
        assert!(
            (l.loss - want).abs() <= 1e-9 * want,
            "loss is 0.5·LM + 0.5·map: {l:?}"
        );
    }
    let bits = encoder_bits(&t);

    let dir = std::env::temp_dir().join(format!("train-map-{}", std::process::id()));
    let mut a = Trainer::new(&m, options(2e-2), ex.len(), None).unwrap();
    for _ in 0..3 {
        a.train_step(&ex).unwrap();
    }
    a.save_checkpoint(&dir).unwrap();
    let mut b = Trainer::new(&m, options(2e-2), ex.len(), None).unwrap();
    b.resume(&dir).unwrap();
    let rest: Vec<f64> = (3..6).map(|_| b.train_step(&ex).unwrap().loss).collect();
    let want: Vec<f64> = logs[3..].iter().map(|l| l.loss).collect();
    assert_eq!(rest, want, "resumed loss curve differs");
    assert_eq!(encoder_bits(&b), bits, "resumed encoder differs");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_step_along_the_chain_gradient_changes_the_loss_by_its_square_norm() {
    let m = tiny_llama(Variant::Register);
    let gpu = m.gpu.clone();
    // One example, batch 1: every step sees it; lr 0: a step only fills Adam's first moment,
    // m = (1 − β1)·g.
    let (_, ex) = sample_episodes(&m, 1, 2);
    let frozen = TrainOptions {
        adapter: AdapterSpec {
            layers: 0..2,
            ..options(0.0).adapter
        },
        batch_size: 1,
        ..options(0.0)
    };
    let dir = std::env::temp_dir().join(format!("train-map-grad-{}", std::process::id()));
    let mut t = Trainer::new(&m, frozen.clone(), 1, None).unwrap();
    let l0 = t.train_step(&ex).unwrap().loss;
    t.save_checkpoint(&dir).unwrap();
    let bytes = std::fs::read(dir.join("state.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let grad = |name: &str| -> Vec<f64> {
        let v = st.tensor(&format!("map_adam_m/{name}")).unwrap();
        bytemuck::pod_collect_to_vec::<u8, f32>(v.data())
            .iter()
            .map(|&x| x as f64 / 0.1)
            .collect()
    };
    // The projector's last layer only reaches the loss through the LLM (the LM path); the
    // first GCN layer reaches it through both terms.
    for names in [
        &["proj.fc2.weight", "proj.fc2.bias"][..],
        &["gcn1.w_self", "gcn2.weight", "proj.fc1.weight"][..],
    ] {
        let g: Vec<Vec<f64>> = names.iter().map(|n| grad(n)).collect();
        let norm2: f64 = g.iter().flatten().map(|x| x * x).sum();
        assert!(norm2 > 0.0, "{names:?}: no gradient");
        let eps = 1e-3 / norm2;
        // Central: (L(w + εg) − L(w − εg)) / 2 = ε‖g‖² + O(ε³), free of the curvature term.
        let moved_loss = |sign: f64| {
            let mut p = Trainer::new(&m, frozen.clone(), 1, None).unwrap();
            let enc = &p.map.as_ref().unwrap().encoder;
            for (name, gi) in names.iter().zip(&g) {
                let (_, tensor) = enc
                    .parameters()
                    .into_iter()
                    .find(|(n, _)| n == name)
                    .unwrap();
                let moved: Vec<f32> = tensor
                    .read_f32(&gpu)
                    .unwrap()
                    .iter()
                    .zip(gi)
                    .map(|(&w, &d)| (w as f64 + sign * eps * d) as f32)
                    .collect();
                tensor.write_f32(&gpu, 0, &moved).unwrap();
            }
            p.train_step(&ex).unwrap().loss
        };
        let (got, want) = ((moved_loss(1.0) - moved_loss(-1.0)) / 2.0, eps * norm2);
        eprintln!("{names:?}: Δloss {got:.6e}, ε‖g‖² {want:.6e} (loss {l0:.4})");
        assert!(
            (got - want).abs() <= 0.02 * want,
            "{names:?}: the loss moved {got:.4e} along the gradient, want {want:.4e}"
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}
