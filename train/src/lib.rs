//! visdyn's trainer (docs/training.md).
//!
//! - [`env_pool`]: `EnvPool`, simulator workers behind one shared-memory file
//!   (futex handshake, observations read straight into tensors);
//! - [`config`]: the typed TOML configs of both phases (`deny_unknown_fields`,
//!   validation naming the key; the sim table checked by the simulator itself);
//! - [`ppo`]: GAE, the PPO loss, the Gaussian, Adam with exportable state, gradient
//!   clipping (pure functions, parity-tested against PyTorch);
//! - [`agent`]: encoder + policy, frame representation and history;
//! - [`cmd_vel_loop`]: training through `cmd_vel_node`'s safety layer (`env.cmd_vel_safety`);
//! - [`run`]: run folders, CSVs, atomic checkpoints;
//! - [`phase1`]: the phase-1 PPO loop with exact resume;
//! - [`phase2`]: the dynamics module from bags + on-policy rounds, exact resume;
//! - [`imitation`]: DAgger's aggregated data set (phase 1's imitation iterations);
//! - [`rollout`]: the one deterministic flight (the nodes' own logic), for
//!   phase 1's evaluations, phase 2's flights and `train evaluate`;
//! - [`evaluate`]: `train evaluate`, a learned agent folder flown through [`rollout`];
//! - [`tracks`]: predicted vs true object tracks of an agent's dynamics module;
//! - [`frames`]: the encoder's recorded image datasets;
//! - [`pretrain`]: self-supervised pretraining of the ViT encoder (DINO + iBOT);
//! - [`probe`]: linear probes of what an encoder's tokens say about the scene;
//! - [`memory`]: the C heap kept from unmapping the minibatches' blocks.

pub mod agent;
pub mod anticipation;
pub mod cmd_vel_loop;
pub mod config;
pub mod env_pool;
pub mod evaluate;
pub mod frames;
pub mod imitation;
pub mod in_loop;
pub mod memory;
pub mod phase1;
pub mod phase2;
pub mod ppo;
pub mod pretrain;
pub mod probe;
pub mod rollout;
pub mod run;
pub mod tracks;

pub use config::TrainConfig;
pub use env_pool::{EnvError, EnvPool, PoolSpec};
