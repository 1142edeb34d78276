//! Where the trainer's time goes (issue 26): the rollout's batch-2 forward, the
//! update's minibatch forward + backward, with raw images (trained encoder)
//! and cached tokens (frozen encoder), on 1 and 2 threads.
//!
//!   cargo run --release -p visdyn-train --example profile_forward -- train/configs/bench_ppo.toml
use std::time::Instant;
use tch::{Device, Kind, Tensor};
use visdyn_train::agent::Agent;
use visdyn_train::TrainConfig;

fn time(label: &str, reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    let t0 = Instant::now();
    for _ in 0..reps {
        f();
    }
    let ms = t0.elapsed().as_secs_f64() * 1000.0 / reps as f64;
    println!("{label:<58} {ms:8.3} ms");
    ms
}

fn main() -> anyhow::Result<()> {
    let path = std::env::args().nth(1).expect("config");
    let mut cfg = TrainConfig::load(std::path::Path::new(&path))?;
    cfg.model.init_from = None;
    for frozen in [false, true] {
        cfg.model.freeze = if frozen {
            vec!["encoder".into()]
        } else {
            vec![]
        };
        let agent = Agent::new(&cfg, Device::Cpu)?;
        let (h, w) = cfg.image_size();
        let rows = cfg.p_max() as i64 + 1;
        let tag = if frozen {
            "cached tokens"
        } else {
            "raw images"
        };
        for threads in [1, 2] {
            tch::set_num_threads(threads);
            for (b, reps) in [(2i64, 300usize), (128, 10)] {
                let img =
                    Tensor::randint(255, [b, h as i64, w as i64, 3], (Kind::Uint8, Device::Cpu));
                let rep = agent.frame_rep(&img).unwrap().unsqueeze(1);
                let privileged = Tensor::randn([b, rows * 9], (Kind::Float, Device::Cpu));
                let mask = Tensor::ones([b, rows], (Kind::Float, Device::Cpu));
                let prev = Tensor::zeros([b, 3], (Kind::Float, Device::Cpu));
                time(
                    &format!("{tag}: frame_rep b={b} thr={threads}"),
                    reps,
                    || {
                        let _ = tch::no_grad(|| agent.frame_rep(&img));
                    },
                );
                time(
                    &format!("{tag}: forward no_grad b={b} thr={threads}"),
                    reps,
                    || {
                        let _ =
                            tch::no_grad(|| agent.forward(Some(&rep), &privileged, &mask, &prev));
                    },
                );
                if b > 2 {
                    time(
                        &format!("{tag}: forward+backward b={b} thr={threads}"),
                        reps,
                        || {
                            let out = agent.forward(Some(&rep), &privileged, &mask, &prev);
                            (out.mean.sum(Kind::Float) + out.value.sum(Kind::Float)).backward();
                        },
                    );
                }
            }
        }
    }
    Ok(())
}
