//! `EnvPool`: N simulator workers (`python -m visdyn_bridge.sim.shm_worker`), one
//! `VisdynEnv` each, driven through one shared-memory file under `/dev/shm`.
//!
//! The layout (header, per-env control records, struct-of-arrays observation
//! blocks) is `train/shm_layout.toml`; both sides take its named constants
//! generated from it ([`shm_layout`] here, `visdyn_bridge.sim.shm_layout` in the
//! worker; `train/codegen/gen_shm_layout.py --check`). This file writes the
//! header and the worker checks it field by field. A step: write the N actions
//! in place, bump each env's `seq_cmd` and futex-wake it, then futex-wait on each
//! `seq_done`; the observation blocks are then read straight into tensors (one copy
//! per block). No pipes, no pickling, no Python in the trainer's process.
//!
//! Semantics are `VisdynVecEnv`'s: env i's first episode has seed `seed + i` and the
//! following ones come from that episode seed stream (`VisdynEnv.reset()` rule);
//! SAME_STEP autoreset with the final observation in [`StepOut::final_obs`]; episode
//! statistics in [`EpisodeStats`]. A worker that dies, reports an error or does not
//! answer within `step_timeout` is an [`EnvError`] naming it; drop stops the
//! workers (close command, then kill) and the workers also exit on their own when
//! the trainer's process is gone.

use std::ffi::CString;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use tch::{Kind, Tensor};

// The shared-memory layout, generated from `train/shm_layout.toml`.
#[path = "shm_layout.rs"]
pub mod shm_layout;

use shm_layout::{block, hdr, rec, BLOCKS, CMD_CLOSE, CMD_RESET, CMD_STEP};
pub use shm_layout::{ERROR_BYTES, HEADER_BYTES, MAGIC, RECORD_BYTES, VERSION};
use shm_layout::{STATUS_ERROR, STATUS_READY};
/// `world.OUTCOMES` in the simulator, by the index the worker writes.
pub const OUTCOMES: [&str; 5] = ["success", "crash", "hit", "out_of_bounds", "timeout"];

#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error("EnvPool: worker {index} (pid {pid}) died (exit status {status}){stderr}")]
    Died {
        index: usize,
        pid: u32,
        status: String,
        stderr: String,
    },
    #[error("EnvPool: worker {index} (pid {pid}) raised:\n{message}")]
    Raised {
        index: usize,
        pid: u32,
        message: String,
    },
    #[error("EnvPool: worker {index} (pid {pid}) did not answer `{what}` within {timeout_s:.1} s")]
    Timeout {
        index: usize,
        pid: u32,
        what: &'static str,
        timeout_s: f64,
    },
    #[error("EnvPool: {0}")]
    Setup(String),
    #[error("EnvPool: {0}: {1}")]
    Io(String, std::io::Error),
}

/// How to start a pool.
#[derive(Debug, Clone)]
pub struct PoolSpec {
    pub num_envs: usize,
    /// The SimConfig as plain data (validated by the workers' `SimConfig.from_dict`).
    pub sim_config: serde_json::Value,
    /// Image height, width and P_max as the sim config gives them.
    pub height: usize,
    pub width: usize,
    pub p_max: usize,
    /// Per-episode condition presets (name, weight); empty: the sim config's own.
    pub conditions: Vec<(String, f64)>,
    /// Python interpreter (the venv's `python` by default).
    pub python: String,
    /// Longest wait for one worker to answer a command.
    pub step_timeout: Duration,
    /// Longest wait for a worker to start (imports, pybullet).
    pub start_timeout: Duration,
    /// Pin worker i to CPU i when there are at least N CPUs.
    pub pin_workers: bool,
    /// The workers label every observation with the scripted expert's action
    /// ([`EnvPool::expert_actions`]; imitation iterations). Costs the expert's time.
    pub expert_labels: bool,
}

/// Statistics of a finished episode (from the simulator's `info["episode"]`).
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeStats {
    pub env_index: usize,
    pub episode_return: f64,
    pub length: i64,
    pub outcome: String,
    pub gates_passed: i32,
    pub gate_count: i32,
    pub hits: i32,
    pub seed: i64,
    pub condition: String,
    pub actions_clamped: i64,
    /// Sim time of the episode, s.
    pub time_s: f64,
    /// Mean time between gates (the first from the start), s; `None`: no gate passed.
    pub mean_time_between_gates_s: Option<f64>,
}

/// A batch of observations: `image (n, h, w, 3) uint8`, `privileged (n, (p_max+1)*9)`,
/// `mask (n, p_max+1)`, `prev_action (n, 3)` float32.
#[derive(Debug)]
pub struct Obs {
    pub image: Tensor,
    pub privileged: Tensor,
    pub mask: Tensor,
    pub prev_action: Tensor,
}

impl Obs {
    pub fn shallow_clone(&self) -> Obs {
        Obs {
            image: self.image.shallow_clone(),
            privileged: self.privileged.shallow_clone(),
            mask: self.mask.shallow_clone(),
            prev_action: self.prev_action.shallow_clone(),
        }
    }
}

/// The result of one vectorized step.
#[derive(Debug)]
pub struct StepOut {
    /// The next observations (a new episode's first where an episode ended).
    pub obs: Obs,
    pub reward: Vec<f64>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    /// Where an episode ended: its last observation (rows of other envs are stale).
    pub final_obs: Option<Obs>,
    /// The episodes that ended at this step.
    pub episodes: Vec<EpisodeStats>,
}

/// Position of each env in its episode seed stream (for exact resume: the stream's
/// first seed, the episode index in it; plus the actions since that episode's reset).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EnvCursor {
    pub first_seed: u64,
    pub episode_index: u64,
    pub episode_seed: i64,
    pub actions: Vec<[f32; 3]>,
}

/// Where each block starts (indexed by [`block`]) and the file's size.
#[derive(Debug, Clone, Copy)]
struct Layout {
    offsets: [usize; BLOCKS.len()],
    total: usize,
}

/// `World.track_row`: the drone's world position and the rows' frame yaw ...
pub const TRACK_HEAD: usize = 4;
/// ... then per projectile row: id (-1 none), world x, y, z, in camera view.
pub const TRACK_WIDTH: usize = 5;

/// Length of one track row for a mask of `mlen` (= P_max + 1) rows.
pub fn track_len(mlen: usize) -> usize {
    TRACK_HEAD + TRACK_WIDTH * (mlen - 1)
}

fn align(x: usize) -> usize {
    x.div_ceil(shm_layout::ALIGN) * shm_layout::ALIGN
}

impl Layout {
    fn new(n: usize, h: usize, w: usize, plen: usize, mlen: usize) -> Self {
        // one env's row of each block, bytes
        let mut row = [0usize; BLOCKS.len()];
        row[block::RECORDS] = RECORD_BYTES;
        row[block::ACTIONS] = 3 * 4;
        row[block::IMAGE] = h * w * 3;
        row[block::PRIVILEGED] = plen * 4;
        row[block::MASK] = mlen * 4;
        row[block::PREV_ACTION] = 3 * 4;
        row[block::FINAL_IMAGE] = h * w * 3;
        row[block::FINAL_PRIVILEGED] = plen * 4;
        row[block::FINAL_MASK] = mlen * 4;
        row[block::FINAL_PREV_ACTION] = 3 * 4;
        row[block::TRACK] = track_len(mlen) * 4;
        row[block::ERRORS] = ERROR_BYTES;
        let mut offsets = [0usize; BLOCKS.len()];
        let mut off = HEADER_BYTES;
        for (o, r) in offsets.iter_mut().zip(row) {
            *o = off;
            off = align(off + n * r);
        }
        Layout {
            offsets,
            total: off,
        }
    }

    fn at(&self, b: usize) -> usize {
        self.offsets[b]
    }

    /// The header the workers check ([`hdr`]).
    fn header(&self, n: usize, h: usize, w: usize, plen: usize, mlen: usize) -> Vec<u8> {
        let mut out = vec![0u8; HEADER_BYTES];
        let mut put = |off: usize, bytes: &[u8]| out[off..off + bytes.len()].copy_from_slice(bytes);
        put(hdr::MAGIC, MAGIC);
        put(hdr::VERSION, &VERSION.to_le_bytes());
        put(hdr::NUM_ENVS, &(n as u32).to_le_bytes());
        put(hdr::HEIGHT, &(h as u32).to_le_bytes());
        put(hdr::WIDTH, &(w as u32).to_le_bytes());
        put(hdr::PRIV_LEN, &(plen as u32).to_le_bytes());
        put(hdr::MASK_LEN, &(mlen as u32).to_le_bytes());
        put(hdr::ACTION_DIM, &3u32.to_le_bytes());
        put(hdr::RECORD_SIZE, &(RECORD_BYTES as u32).to_le_bytes());
        for (k, o) in self.offsets.iter().enumerate() {
            put(hdr::OFFSETS + 8 * k, &(*o as u64).to_le_bytes());
        }
        put(hdr::TOTAL_SIZE, &(self.total as u64).to_le_bytes());
        out
    }
}

struct Shm {
    ptr: *mut u8,
    len: usize,
}

impl Shm {
    fn create(path: &Path, len: usize) -> Result<Self, EnvError> {
        let c = CString::new(path.as_os_str().as_encoded_bytes())
            .map_err(|_| EnvError::Setup("shm path has a NUL".into()))?;
        let what = || format!("shared memory {}", path.display());
        // SAFETY: plain libc calls on a path we own; every result is checked.
        unsafe {
            let fd = libc::open(
                c.as_ptr(),
                libc::O_RDWR | libc::O_CREAT | libc::O_EXCL | libc::O_CLOEXEC,
                0o600,
            );
            if fd < 0 {
                return Err(EnvError::Io(what(), std::io::Error::last_os_error()));
            }
            if libc::ftruncate(fd, len as libc::off_t) != 0 {
                let e = std::io::Error::last_os_error();
                libc::close(fd);
                libc::unlink(c.as_ptr());
                return Err(EnvError::Io(what(), e));
            }
            let ptr = libc::mmap(
                std::ptr::null_mut(),
                len,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_SHARED,
                fd,
                0,
            );
            libc::close(fd);
            if ptr == libc::MAP_FAILED {
                let e = std::io::Error::last_os_error();
                libc::unlink(c.as_ptr());
                return Err(EnvError::Io(what(), e));
            }
            Ok(Shm {
                ptr: ptr as *mut u8,
                len,
            })
        }
    }

    fn bytes(&self, off: usize, len: usize) -> &[u8] {
        assert!(off + len <= self.len);
        // SAFETY: in bounds of our mapping; workers only write while we wait.
        unsafe { std::slice::from_raw_parts(self.ptr.add(off), len) }
    }

    fn write(&self, off: usize, data: &[u8]) {
        assert!(off + data.len() <= self.len);
        // SAFETY: in bounds; the worker of this region is idle (between commands).
        unsafe { std::ptr::copy_nonoverlapping(data.as_ptr(), self.ptr.add(off), data.len()) }
    }

    fn atomic(&self, off: usize) -> &AtomicU32 {
        assert!(off.is_multiple_of(4) && off + 4 <= self.len);
        // SAFETY: aligned, in bounds, lives as long as the mapping.
        unsafe { &*(self.ptr.add(off) as *const AtomicU32) }
    }

    fn read<T: Copy>(&self, off: usize) -> T {
        assert!(off + std::mem::size_of::<T>() <= self.len);
        // SAFETY: in bounds; unaligned read of a plain value.
        unsafe { std::ptr::read_unaligned(self.ptr.add(off) as *const T) }
    }

    fn put<T: Copy>(&self, off: usize, v: T) {
        assert!(off + std::mem::size_of::<T>() <= self.len);
        // SAFETY: as above.
        unsafe { std::ptr::write_unaligned(self.ptr.add(off) as *mut T, v) }
    }
}

impl Drop for Shm {
    fn drop(&mut self) {
        // SAFETY: our own mapping.
        unsafe {
            libc::munmap(self.ptr as *mut libc::c_void, self.len);
        }
    }
}

// The mapping is only touched by the pool's owner (and the workers, by protocol).
unsafe impl Send for Shm {}

fn futex_wait(word: &AtomicU32, expected: u32, timeout: Duration) {
    let ts = libc::timespec {
        tv_sec: timeout.as_secs() as libc::time_t,
        tv_nsec: timeout.subsec_nanos() as libc::c_long,
    };
    // SAFETY: a futex wait on a word in a shared mapping (not FUTEX_PRIVATE).
    unsafe {
        libc::syscall(
            libc::SYS_futex,
            word as *const AtomicU32,
            libc::FUTEX_WAIT,
            expected,
            &ts as *const libc::timespec,
            std::ptr::null::<u32>(),
            0,
        );
    }
}

fn futex_wake(word: &AtomicU32) {
    // SAFETY: as above.
    unsafe {
        libc::syscall(
            libc::SYS_futex,
            word as *const AtomicU32,
            libc::FUTEX_WAKE,
            i32::MAX,
            std::ptr::null::<libc::timespec>(),
            std::ptr::null::<u32>(),
            0,
        );
    }
}

/// The `python` of the project's venv (`$VIRTUAL_ENV/bin/python`), else `python3`.
pub fn default_python() -> String {
    match std::env::var("VIRTUAL_ENV") {
        Ok(v) if Path::new(&v).join("bin/python").exists() => format!("{v}/bin/python"),
        _ => "python3".into(),
    }
}

/// Validates a SimConfig dict with the simulator's own `SimConfig.from_dict`
/// (before any work starts); the error names the key, e.g.
/// `SimConfig.course.num_gatez: unknown field of CourseConfig`.
pub fn check_sim_config(python: &str, sim_config: &serde_json::Value) -> anyhow::Result<()> {
    let dir = tempdir("check")?;
    let path = dir.join("sim.json");
    std::fs::write(&path, serde_json::to_vec(sim_config)?)?;
    let out = Command::new(python)
        .args(["-m", "visdyn_bridge.sim.shm_worker", "--check-config"])
        .arg(&path)
        .output();
    let _ = std::fs::remove_dir_all(&dir);
    let out = out.map_err(|e| anyhow::anyhow!("could not run {python}: {e}"))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        let line = err
            .lines()
            .rev()
            .find(|l| !l.trim().is_empty())
            .unwrap_or("");
        anyhow::bail!("config `sim`: {}", line.trim());
    }
    Ok(())
}

fn tempdir(tag: &str) -> std::io::Result<PathBuf> {
    let base = std::env::temp_dir();
    for k in 0..1000u32 {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.subsec_nanos())
            .unwrap_or(0);
        let p = base.join(format!("visdyn-{tag}-{}-{}-{k}", std::process::id(), nanos));
        if std::fs::create_dir(&p).is_ok() {
            return Ok(p);
        }
    }
    Err(std::io::Error::other("no temp dir"))
}

/// A pool of simulator workers sharing one memory file.
pub struct EnvPool {
    spec: PoolSpec,
    shm: Shm,
    layout: Layout,
    children: Vec<Child>,
    seq: Vec<u32>,
    cursors: Vec<EnvCursor>,
    plen: usize,
    mlen: usize,
    tmp: PathBuf,
    closed: bool,
}

impl EnvPool {
    /// Starts the workers and waits until each is ready (a failure names the worker).
    pub fn new(spec: PoolSpec) -> Result<Self, EnvError> {
        let n = spec.num_envs;
        if n == 0 {
            return Err(EnvError::Setup("num_envs must be >= 1".into()));
        }
        let (h, w) = (spec.height, spec.width);
        let mlen = spec.p_max + 1;
        let plen = mlen * 9;
        let layout = Layout::new(n, h, w, plen, mlen);
        let tmp = tempdir("pool").map_err(|e| EnvError::Io("temp dir".into(), e))?;
        let shm_dir = if Path::new("/dev/shm").is_dir() {
            PathBuf::from("/dev/shm")
        } else {
            tmp.clone()
        };
        let stamp = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0);
        let shm_path = shm_dir.join(format!("visdyn-pool-{}-{stamp}", std::process::id()));
        let shm = Shm::create(&shm_path, layout.total)?;
        shm.write(0, &layout.header(n, h, w, plen, mlen));

        let cfg_path = tmp.join("sim.json");
        let io = |what: &str, e| EnvError::Io(what.to_string(), e);
        std::fs::write(&cfg_path, serde_json::to_vec(&spec.sim_config).unwrap())
            .map_err(|e| io("sim.json", e))?;
        let cond_path = tmp.join("conditions.json");
        if !spec.conditions.is_empty() {
            let names: Vec<&str> = spec.conditions.iter().map(|c| c.0.as_str()).collect();
            let weights: Vec<f64> = spec.conditions.iter().map(|c| c.1).collect();
            let v = serde_json::json!({"names": names, "weights": weights});
            std::fs::write(&cond_path, v.to_string()).map_err(|e| io("conditions.json", e))?;
        }
        let cpus = available_cpus();
        let mut pool = EnvPool {
            spec: spec.clone(),
            shm,
            layout,
            children: Vec::with_capacity(n),
            seq: vec![0; n],
            cursors: (0..n)
                .map(|_| EnvCursor {
                    first_seed: 0,
                    episode_index: 0,
                    episode_seed: -1,
                    actions: Vec::new(),
                })
                .collect(),
            plen,
            mlen,
            tmp: tmp.clone(),
            closed: false,
        };
        for i in 0..n {
            let log = tmp.join(format!("worker-{i}.stderr"));
            let stderr = std::fs::File::create(&log).map_err(|e| io("worker stderr", e))?;
            let mut cmd = Command::new(&spec.python);
            cmd.args(["-m", "visdyn_bridge.sim.shm_worker", "--shm"])
                .arg(&shm_path)
                .arg("--index")
                .arg(i.to_string())
                .arg("--config")
                .arg(&cfg_path)
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(stderr)
                // the worker's texture files live in the pool's folder, removed
                // with it even when a worker is killed (its atexit never runs)
                .env(TEXTURE_DIR_ENV, tmp.join(format!("textures-{i}")));
            if !spec.conditions.is_empty() {
                cmd.arg("--conditions").arg(&cond_path);
            }
            if spec.expert_labels {
                cmd.arg("--expert");
            }
            if spec.pin_workers && cpus.len() >= n {
                cmd.arg("--pin-cpu").arg(cpus[i].to_string());
            }
            let child = cmd.spawn().map_err(|e| {
                let _ = std::fs::remove_file(&shm_path);
                EnvError::Setup(format!("could not start worker {i} ({}): {e}", spec.python))
            })?;
            pool.children.push(child);
        }
        let deadline = Instant::now() + spec.start_timeout;
        let ready = (0..n).try_for_each(|i| pool.wait_ready(i, deadline));
        // every worker has mapped the file (or failed): it need not stay in /dev/shm
        let _ = std::fs::remove_file(&shm_path);
        ready?;
        Ok(pool)
    }

    pub fn num_envs(&self) -> usize {
        self.spec.num_envs
    }

    pub fn spec(&self) -> &PoolSpec {
        &self.spec
    }

    /// Process ids of the workers.
    pub fn pids(&self) -> Vec<u32> {
        self.children.iter().map(|c| c.id()).collect()
    }

    /// Each env's position in its episode stream plus the actions since its reset.
    pub fn cursors(&self) -> &[EnvCursor] {
        &self.cursors
    }

    fn rec(&self, i: usize) -> usize {
        self.layout.at(block::RECORDS) + i * RECORD_BYTES
    }

    fn status(&self, i: usize) -> u32 {
        self.shm
            .atomic(self.rec(i) + rec::STATUS)
            .load(Ordering::Acquire)
    }

    fn error_text(&self, i: usize) -> String {
        let b = self
            .shm
            .bytes(self.layout.at(block::ERRORS) + i * ERROR_BYTES, ERROR_BYTES);
        let end = b.iter().position(|&c| c == 0).unwrap_or(b.len());
        String::from_utf8_lossy(&b[..end]).trim_end().to_string()
    }

    fn failure(&mut self, i: usize) -> Option<EnvError> {
        let pid = self.children[i].id();
        if self.status(i) == STATUS_ERROR {
            return Some(EnvError::Raised {
                index: i,
                pid,
                message: self.error_text(i),
            });
        }
        match self.children[i].try_wait() {
            Ok(Some(st)) => {
                let stderr = std::fs::read_to_string(self.tmp.join(format!("worker-{i}.stderr")))
                    .unwrap_or_default();
                let tail: Vec<&str> = stderr.lines().rev().take(15).collect();
                let tail: Vec<&str> = tail.into_iter().rev().collect();
                Some(EnvError::Died {
                    index: i,
                    pid,
                    status: st.to_string(),
                    stderr: if tail.is_empty() {
                        String::new()
                    } else {
                        format!("; its stderr ends:\n{}", tail.join("\n"))
                    },
                })
            }
            _ => None,
        }
    }

    fn wait_ready(&mut self, i: usize, deadline: Instant) -> Result<(), EnvError> {
        loop {
            if self.status(i) == STATUS_READY {
                return Ok(());
            }
            if let Some(e) = self.failure(i) {
                return Err(e);
            }
            if Instant::now() > deadline {
                return Err(EnvError::Timeout {
                    index: i,
                    pid: self.children[i].id(),
                    what: "start",
                    timeout_s: self.spec.start_timeout.as_secs_f64(),
                });
            }
            let done = self.shm.atomic(self.rec(i) + rec::SEQ_DONE);
            futex_wait(
                done,
                done.load(Ordering::Acquire),
                Duration::from_millis(20),
            );
        }
    }

    fn send(&mut self, i: usize, cmd: u32) {
        let r = self.rec(i);
        self.shm.put::<u32>(r + rec::CMD, cmd);
        self.seq[i] = self.seq[i].wrapping_add(1);
        let w = self.shm.atomic(r + rec::SEQ_CMD);
        w.store(self.seq[i], Ordering::Release);
        futex_wake(w);
    }

    fn wait(&mut self, i: usize, what: &'static str) -> Result<(), EnvError> {
        let start = Instant::now();
        let want = self.seq[i];
        let r = self.rec(i);
        loop {
            let done = self.shm.atomic(r + rec::SEQ_DONE);
            let cur = done.load(Ordering::Acquire);
            if cur == want {
                return Ok(());
            }
            futex_wait(done, cur, Duration::from_millis(50));
            if done.load(Ordering::Acquire) == want {
                return Ok(());
            }
            if let Some(e) = self.failure(i) {
                self.kill_all();
                return Err(e);
            }
            if start.elapsed() > self.spec.step_timeout {
                self.kill_all();
                return Err(EnvError::Timeout {
                    index: i,
                    pid: self.children[i].id(),
                    what,
                    timeout_s: self.spec.step_timeout.as_secs_f64(),
                });
            }
        }
    }

    fn check_open(&self) -> Result<(), EnvError> {
        if self.closed {
            return Err(EnvError::Setup("the pool is closed".into()));
        }
        Ok(())
    }

    /// Resets env i to episode `skip` of the stream that starts at `first_seed` (the
    /// stream `VisdynEnv.reset(seed=first_seed)` starts).
    fn send_reset(&mut self, i: usize, first_seed: u64, skip: u64) {
        let r = self.rec(i);
        self.shm.put::<u64>(r + rec::RESET_FIRST_SEED, first_seed);
        self.shm.put::<u64>(r + rec::RESET_SKIP, skip);
        self.send(i, CMD_RESET);
    }

    fn after_reset(&mut self, i: usize, first_seed: u64) {
        let r = self.rec(i);
        self.cursors[i] = EnvCursor {
            first_seed,
            episode_index: self.shm.read::<i64>(r + rec::EPISODE_INDEX) as u64,
            episode_seed: self.shm.read::<i64>(r + rec::EPISODE_SEED),
            actions: Vec::new(),
        };
    }

    /// Env i starts with seed `seed + i` (as `VisdynVecEnv.reset(seed=seed)`).
    pub fn reset(&mut self, seed: u64) -> Result<Obs, EnvError> {
        self.check_open()?;
        let n = self.num_envs();
        for i in 0..n {
            self.send_reset(i, seed + i as u64, 0);
        }
        for i in 0..n {
            self.wait(i, "reset")?;
            self.after_reset(i, seed + i as u64);
        }
        Ok(self.read_obs(false))
    }

    /// Resets only env i to the first episode of seed `seed` (evaluation).
    pub fn reset_one(&mut self, i: usize, seed: u64) -> Result<(), EnvError> {
        self.check_open()?;
        self.send_reset(i, seed, 0);
        self.wait(i, "reset")?;
        self.after_reset(i, seed);
        Ok(())
    }

    /// Puts every env back where `cursors` say (reset to the episode, then the
    /// recorded actions replayed: the simulator is deterministic) and returns the
    /// observation after each replayed step, per env (the last is the current one).
    pub fn restore(&mut self, cursors: &[EnvCursor]) -> Result<Vec<Vec<Obs>>, EnvError> {
        self.check_open()?;
        let n = self.num_envs();
        if cursors.len() != n {
            return Err(EnvError::Setup(format!(
                "restore: {} cursors for {n} envs",
                cursors.len()
            )));
        }
        let mut seen = Vec::with_capacity(n);
        for (i, c) in cursors.iter().enumerate() {
            self.send_reset(i, c.first_seed, c.episode_index);
            self.wait(i, "reset")?;
            self.after_reset(i, c.first_seed);
            if self.cursors[i].episode_seed != c.episode_seed {
                return Err(EnvError::Setup(format!(
                    "restore: env {i} episode seed {} but the checkpoint has {}",
                    self.cursors[i].episode_seed, c.episode_seed
                )));
            }
            let mut obs = vec![self.read_obs_row(i)];
            for a in &c.actions {
                self.write_action(i, a);
                self.send(i, CMD_STEP);
                self.wait(i, "step")?;
                let r = self.rec(i);
                if self.shm.read::<u8>(r + rec::TERMINATED) != 0
                    || self.shm.read::<u8>(r + rec::TRUNCATED) != 0
                {
                    return Err(EnvError::Setup(format!(
                        "restore: env {i} ended its episode during the replay"
                    )));
                }
                obs.push(self.read_obs_row(i));
            }
            self.cursors[i].actions = c.actions.clone();
            seen.push(obs);
        }
        Ok(seen)
    }

    fn write_action(&self, i: usize, a: &[f32; 3]) {
        let mut b = [0u8; 12];
        for k in 0..3 {
            b[k * 4..k * 4 + 4].copy_from_slice(&a[k].to_le_bytes());
        }
        self.shm.write(self.layout.at(block::ACTIONS) + i * 12, &b);
    }

    /// One step of every env with `actions` (n x 3, m/s; the simulator clamps).
    pub fn step(&mut self, actions: &[[f32; 3]]) -> Result<StepOut, EnvError> {
        self.check_open()?;
        let n = self.num_envs();
        if actions.len() != n {
            return Err(EnvError::Setup(format!(
                "step: {} actions for {n} envs",
                actions.len()
            )));
        }
        for (i, a) in actions.iter().enumerate() {
            self.write_action(i, a);
            self.send(i, CMD_STEP);
        }
        let mut reward = vec![0.0; n];
        let mut terminated = vec![false; n];
        let mut truncated = vec![false; n];
        let mut episodes = Vec::new();
        for i in 0..n {
            self.wait(i, "step")?;
            let r = self.rec(i);
            reward[i] = self.shm.read::<f64>(r + rec::REWARD);
            terminated[i] = self.shm.read::<u8>(r + rec::TERMINATED) != 0;
            truncated[i] = self.shm.read::<u8>(r + rec::TRUNCATED) != 0;
            if terminated[i] || truncated[i] {
                episodes.push(self.episode_stats(i));
                let first = self.cursors[i].first_seed;
                self.after_reset(i, first);
            } else {
                self.cursors[i].actions.push(actions[i]);
            }
        }
        let final_obs = (!episodes.is_empty()).then(|| self.read_obs(true));
        Ok(StepOut {
            obs: self.read_obs(false),
            reward,
            terminated,
            truncated,
            final_obs,
            episodes,
        })
    }

    fn episode_stats(&self, i: usize) -> EpisodeStats {
        let r = self.rec(i);
        let outcome = self.shm.read::<i32>(r + rec::EP_OUTCOME);
        let cond = self.shm.bytes(r + rec::EP_CONDITION, 32);
        let end = cond.iter().position(|&c| c == 0).unwrap_or(32);
        EpisodeStats {
            env_index: i,
            episode_return: self.shm.read::<f64>(r + rec::EP_RETURN),
            length: self.shm.read::<i64>(r + rec::EP_LENGTH),
            outcome: usize::try_from(outcome)
                .ok()
                .and_then(|k| OUTCOMES.get(k))
                .unwrap_or(&"unknown")
                .to_string(),
            gates_passed: self.shm.read::<i32>(r + rec::EP_GATES_PASSED),
            hits: self.shm.read::<i32>(r + rec::EP_HITS),
            gate_count: self.shm.read::<i32>(r + rec::EP_GATE_COUNT),
            seed: self.shm.read::<i64>(r + rec::EP_SEED),
            condition: String::from_utf8_lossy(&cond[..end]).into_owned(),
            actions_clamped: self.shm.read::<i64>(r + rec::EP_ACTIONS_CLAMPED),
            time_s: self.shm.read::<f64>(r + rec::EP_TIME_S),
            mean_time_between_gates_s: Some(
                self.shm.read::<f64>(r + rec::EP_MEAN_TIME_BETWEEN_GATES_S),
            )
            .filter(|t| t.is_finite()),
        }
    }

    fn block(
        &self,
        off: usize,
        rows: usize,
        row_bytes: usize,
        kind: Kind,
        shape: &[i64],
    ) -> Tensor {
        let b = self.shm.bytes(off, rows * row_bytes);
        Tensor::from_data_size(b, shape, kind)
    }

    fn read_obs(&self, final_obs: bool) -> Obs {
        let n = self.num_envs();
        let (h, w) = (self.spec.height as i64, self.spec.width as i64);
        let l = &self.layout;
        let (img, prv, msk, pa) = if final_obs {
            (
                l.at(block::FINAL_IMAGE),
                l.at(block::FINAL_PRIVILEGED),
                l.at(block::FINAL_MASK),
                l.at(block::FINAL_PREV_ACTION),
            )
        } else {
            (
                l.at(block::IMAGE),
                l.at(block::PRIVILEGED),
                l.at(block::MASK),
                l.at(block::PREV_ACTION),
            )
        };
        let ni = n as i64;
        Obs {
            image: self.block(img, n, (h * w * 3) as usize, Kind::Uint8, &[ni, h, w, 3]),
            privileged: self.block(prv, n, self.plen * 4, Kind::Float, &[ni, self.plen as i64]),
            mask: self.block(msk, n, self.mlen * 4, Kind::Float, &[ni, self.mlen as i64]),
            prev_action: self.block(pa, n, 12, Kind::Float, &[ni, 3]),
        }
    }

    /// Env i's track row of its current observation (`World.track_row`:
    /// where the drone and each projectile row's projectile are, with ids):
    /// labels for anticipation, never a pilot's input.
    pub fn track_row(&self, i: usize) -> Vec<f32> {
        let len = track_len(self.mlen);
        let bytes = self
            .shm
            .bytes(self.layout.at(block::TRACK) + i * len * 4, len * 4);
        bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    }

    /// Env i's current observation as a batch of one.
    pub fn read_obs_row(&self, i: usize) -> Obs {
        let (h, w) = (self.spec.height, self.spec.width);
        let l = &self.layout;
        let img_row = h * w * 3;
        Obs {
            image: self.block(
                l.at(block::IMAGE) + i * img_row,
                1,
                img_row,
                Kind::Uint8,
                &[1, h as i64, w as i64, 3],
            ),
            privileged: self.block(
                l.at(block::PRIVILEGED) + i * self.plen * 4,
                1,
                self.plen * 4,
                Kind::Float,
                &[1, self.plen as i64],
            ),
            mask: self.block(
                l.at(block::MASK) + i * self.mlen * 4,
                1,
                self.mlen * 4,
                Kind::Float,
                &[1, self.mlen as i64],
            ),
            prev_action: self.block(
                l.at(block::PREV_ACTION) + i * 12,
                1,
                12,
                Kind::Float,
                &[1, 3],
            ),
        }
    }

    /// Steps only the envs with `active[i]` (evaluation); per env
    /// `Some((reward, terminated, truncated, stats of an ended episode))`.
    #[allow(clippy::type_complexity)]
    pub fn step_active(
        &mut self,
        active: &[bool],
        actions: &[[f32; 3]],
    ) -> Result<Vec<Option<(f64, bool, bool, Option<EpisodeStats>)>>, EnvError> {
        self.check_open()?;
        let n = self.num_envs();
        if active.len() != n || actions.len() != n {
            return Err(EnvError::Setup(
                "step_active: one flag and action per env".into(),
            ));
        }
        for i in (0..n).filter(|&i| active[i]) {
            self.write_action(i, &actions[i]);
            self.send(i, CMD_STEP);
        }
        let mut out = Vec::with_capacity(n);
        for i in 0..n {
            if !active[i] {
                out.push(None);
                continue;
            }
            self.wait(i, "step")?;
            let r = self.rec(i);
            let term = self.shm.read::<u8>(r + rec::TERMINATED) != 0;
            let trunc = self.shm.read::<u8>(r + rec::TRUNCATED) != 0;
            let stats = (term || trunc).then(|| self.episode_stats(i));
            if stats.is_some() {
                let first = self.cursors[i].first_seed;
                self.after_reset(i, first);
            } else {
                self.cursors[i].actions.push(actions[i]);
            }
            out.push(Some((
                self.shm.read::<f64>(r + rec::REWARD),
                term,
                trunc,
                stats,
            )));
        }
        Ok(out)
    }

    /// The scripted expert's action (m/s, world frame) for each env's current
    /// observation, `(n, 3)` float32: the imitation label. Only for a pool started
    /// with `expert_labels`.
    pub fn expert_actions(&self) -> Result<Tensor, EnvError> {
        self.check_labelled("expert_actions")?;
        let n = self.num_envs();
        let mut v = Vec::with_capacity(n * 3);
        for i in 0..n {
            let r = self.rec(i);
            for k in 0..3 {
                let a = self.shm.read::<f32>(r + rec::EXPERT_ACTION + 4 * k);
                if !a.is_finite() {
                    return Err(EnvError::Setup(format!(
                        "expert_actions: env {i} has no finite label ({a})"
                    )));
                }
                v.push(a);
            }
        }
        Ok(Tensor::from_slice(&v).view([n as i64, 3]))
    }

    /// Whether each env's expert action ([`Self::expert_actions`]) is a dodge (1.0:
    /// the expert saw a projectile threat) or gate steering only (0.0), `(n,)`
    /// float32. Only for a pool started with `expert_labels`.
    pub fn expert_dodging(&self) -> Result<Tensor, EnvError> {
        self.check_labelled("expert_dodging")?;
        let n = self.num_envs();
        let mut v = Vec::with_capacity(n);
        for i in 0..n {
            let d = self.shm.read::<f32>(self.rec(i) + rec::EXPERT_DODGING);
            if d != 0.0 && d != 1.0 {
                return Err(EnvError::Setup(format!(
                    "expert_dodging: env {i} has no dodge flag ({d})"
                )));
            }
            v.push(d);
        }
        Ok(Tensor::from_slice(&v))
    }

    /// Open, and started with `expert_labels` (else an error naming `what`).
    fn check_labelled(&self, what: &str) -> Result<(), EnvError> {
        self.check_open()?;
        if !self.spec.expert_labels {
            return Err(EnvError::Setup(format!(
                "{what}: the pool was started without expert_labels"
            )));
        }
        Ok(())
    }

    /// The current observations of every env (one copy per block).
    pub fn observations(&self) -> Obs {
        self.read_obs(false)
    }

    fn kill_all(&mut self) {
        for c in &mut self.children {
            let _ = c.kill();
            let _ = c.wait();
        }
        self.closed = true;
    }

    /// Stops the workers (close command; killed when they do not exit in 2 s).
    pub fn close(&mut self) {
        if self.closed {
            return;
        }
        self.closed = true;
        for i in 0..self.children.len() {
            if matches!(self.children[i].try_wait(), Ok(None)) {
                self.send(i, CMD_CLOSE);
            }
        }
        let deadline = Instant::now() + Duration::from_secs(2);
        for c in &mut self.children {
            loop {
                match c.try_wait() {
                    Ok(Some(_)) | Err(_) => break,
                    Ok(None) if Instant::now() > deadline => {
                        let _ = c.kill();
                        let _ = c.wait();
                        break;
                    }
                    Ok(None) => std::thread::sleep(Duration::from_millis(5)),
                }
            }
        }
        let _ = std::fs::remove_dir_all(&self.tmp);
    }
}

impl Drop for EnvPool {
    fn drop(&mut self) {
        self.close();
        for c in &mut self.children {
            let _ = c.kill();
            let _ = c.wait();
        }
        let _ = std::fs::remove_dir_all(&self.tmp);
    }
}

/// The folder a worker writes its texture files into
/// (`visdyn_bridge.sim.textures`; unset, a temp folder removed at exit).
pub const TEXTURE_DIR_ENV: &str = "VISDYN_TEXTURE_DIR";

fn available_cpus() -> Vec<usize> {
    // SAFETY: sched_getaffinity on our own process with a zeroed set.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) != 0 {
            return Vec::new();
        }
        (0..libc::CPU_SETSIZE as usize)
            .filter(|&c| libc::CPU_ISSET(c, &set))
            .collect()
    }
}
