//! The Rust side of `bench/bench_inference.py` (run that, not this): times, at batch 1
//! on the CPU, one control step of the default stack (patch encoder on the new frame,
//! dynamics module over the last N frames' tokens and actions, policy on the current
//! tokens + predicted tokens + previous action), the same step on the pretrained ViT
//! (`vit_*`), and DINOv2 ViT-S/14 at 224 px, on
//! checkpoints and inputs the Python side wrote. Prints one JSON line of per-iteration
//! times (ms) and writes the outputs for a parity check.

use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Parser;
use tch::{Device, Tensor};
use visdyn_models::checkpoint::read_tensors;
use visdyn_models::{
    Checkpoint, Dinov2, Dynamics, ObjectTokens, PatchEncoder, Policy, PolicyInput,
};

#[derive(Parser, Debug)]
struct Args {
    /// Folder with patch_encoder, dynamics, policy_full, dinov2_vits14 checkpoints and
    /// inputs.safetensors.
    #[arg(long)]
    dir: PathBuf,
    /// Timed control steps.
    #[arg(long, default_value_t = 300)]
    iters: usize,
    /// Timed DINOv2 forwards (0: skip DINOv2).
    #[arg(long, default_value_t = 10)]
    dinov2_iters: usize,
    #[arg(long, default_value_t = 20)]
    warmup: usize,
    /// Intra-op threads (libtorch).
    #[arg(long, default_value_t = 2)]
    threads: i32,
    /// Write the outputs here (safetensors) for the parity check.
    #[arg(long)]
    outputs: Option<PathBuf>,
}

/// The stack's image encoder: the patch encoder (the default) or the frozen ViT.
enum Encoder {
    Patch(PatchEncoder),
    Vit(Dinov2),
}

struct Stack {
    encoder: Encoder,
    dynamics: Dynamics,
    policy: Policy,
}

struct StepOut {
    mean: Tensor,
    value: Tensor,
    predicted: Tensor,
}

impl Stack {
    /// One control step. `history` holds the previous N-1 frames' tokens
    /// (1, N-1, tokens, dim); `actions` the last N previous actions (1, N, 3).
    fn step(
        &self,
        image: &Tensor,
        history: &Tensor,
        actions: &Tensor,
        checked: bool,
    ) -> Result<StepOut> {
        let prev_action = actions.select(1, actions.size()[1] - 1);
        let tokens = match (&self.encoder, checked) {
            (Encoder::Patch(e), true) => e.forward(image)?,
            (Encoder::Patch(e), false) => e.forward_unchecked(image),
            (Encoder::Vit(e), _) => e.patch_tokens(image)?,
        }; // (1, tokens, dim)
        let current = tokens.unsqueeze(1); // (1, 1, tokens, dim)
        let all = Tensor::cat(&[history, &current], 1); // (1, N, tokens, dim)
        let dyn_out = if checked {
            self.dynamics.forward(&all, actions, None)?
        } else {
            self.dynamics.forward_unchecked(&all, actions, None)
        };
        let input = PolicyInput {
            prev_action: &prev_action,
            image_tokens: Some(&current),
            objects: Some(ObjectTokens::Predicted {
                tokens: &dyn_out.tokens,
                mask: &dyn_out.mask,
            }),
            futures: None,
        };
        let out = if checked {
            self.policy.forward(&input)?
        } else {
            self.policy.forward_unchecked(&input)
        };
        Ok(StepOut {
            mean: out.mean,
            value: out.value,
            predicted: dyn_out.tokens,
        })
    }
}

fn time_ms(warmup: usize, iters: usize, mut f: impl FnMut() -> Result<()>) -> Result<Vec<f64>> {
    for _ in 0..warmup {
        f()?;
    }
    let mut samples = Vec::with_capacity(iters);
    for _ in 0..iters {
        let t0 = Instant::now();
        f()?;
        samples.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    Ok(samples)
}

fn main() -> Result<()> {
    let args = Args::parse();
    tch::set_num_threads(args.threads);
    let _guard = tch::no_grad_guard();
    let dev = Device::Cpu;
    let d = &args.dir;
    let stack = Stack {
        encoder: Encoder::Patch(
            Checkpoint::<PatchEncoder>::load(&d.join("patch_encoder"), dev)?.model,
        ),
        dynamics: Checkpoint::<Dynamics>::load(&d.join("dynamics"), dev)?.model,
        policy: Checkpoint::<Policy>::load(&d.join("policy_full"), dev)?.model,
    };
    let inputs: HashMap<String, Tensor> = read_tensors(&d.join("inputs.safetensors"))?
        .into_iter()
        .collect();
    let get = |k: &str| {
        inputs
            .get(k)
            .with_context(|| format!("inputs.safetensors has no `{k}`"))
    };
    let (image, history, actions) = (get("image")?, get("history")?, get("actions")?);

    // checked (the public API) and unchecked steps interleaved, so drift in the
    // machine's load hits both alike
    let mut results: Vec<(&str, Vec<f64>)> = Vec::new();
    let (mut checked, mut unchecked) = (Vec::new(), Vec::new());
    for i in 0..args.warmup + args.iters {
        let c = time_ms(0, 1, || {
            stack.step(image, history, actions, true).map(|_| ())
        })?;
        let u = time_ms(0, 1, || {
            stack.step(image, history, actions, false).map(|_| ())
        })?;
        if i >= args.warmup {
            checked.extend(c);
            unchecked.extend(u);
        }
    }
    results.push(("default_step_ms", checked));
    results.push(("default_step_unchecked_ms", unchecked));

    let mut outs = Vec::new();
    let step = stack.step(image, history, actions, true)?;
    outs.push(("mean".to_string(), step.mean));
    outs.push(("value".to_string(), step.value));
    outs.push(("predicted_tokens".to_string(), step.predicted));

    // the same step on the pretrained ViT (checked inputs, as a node runs it)
    let vit = Stack {
        encoder: Encoder::Vit(Checkpoint::<Dinov2>::load(&d.join("vit_encoder"), dev)?.model),
        dynamics: Checkpoint::<Dynamics>::load(&d.join("vit_dynamics"), dev)?.model,
        policy: Checkpoint::<Policy>::load(&d.join("vit_policy_full"), dev)?.model,
    };
    let vit_history = get("vit_history")?;
    let samples = time_ms(args.warmup, args.iters, || {
        vit.step(image, vit_history, actions, true).map(|_| ())
    })?;
    results.push(("vit_step_ms", samples));
    let step = vit.step(image, vit_history, actions, true)?;
    outs.push(("vit_mean".to_string(), step.mean));
    outs.push(("vit_value".to_string(), step.value));
    outs.push(("vit_predicted_tokens".to_string(), step.predicted));

    if args.dinov2_iters > 0 {
        let (_vs, dino) = Dinov2::load(
            &d.join("dinov2_vits14.safetensors"),
            &Default::default(),
            dev,
        )?;
        let img224 = get("image224")?;
        let samples = time_ms(2, args.dinov2_iters, || {
            dino.patch_tokens(img224).map(|_| ()).map_err(Into::into)
        })?;
        results.push(("dinov2_224_ms", samples));
        outs.push((
            "dinov2_patch_tokens".to_string(),
            dino.patch_tokens(img224)?,
        ));
    }
    if let Some(path) = &args.outputs {
        Tensor::write_safetensors(&outs, path)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    let json: serde_json::Map<String, serde_json::Value> = results
        .into_iter()
        .map(|(k, v)| (k.to_string(), serde_json::json!(v)))
        .collect();
    println!("{}", serde_json::Value::Object(json));
    Ok(())
}
