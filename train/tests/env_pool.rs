//! EnvPool semantics against a plain VisdynEnv (tests/reference_env.py): seeding
//! (env i = seed + i), the same observations, rewards and episode outcomes under
//! the same actions, SAME_STEP autoreset with the final observation, the next
//! episode from the seed stream; restore by replay; a dead worker is an error
//! naming it (no hang); a worker that fails its header check reports why.

mod common;

use std::process::Command;
use std::time::{Duration, Instant};

use common::*;
use tch::Kind;
use visdyn_train::env_pool::{EnvError, EnvPool, PoolSpec};

fn vecf(t: &tch::Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(&t.to_kind(Kind::Float).contiguous().view(-1)).unwrap()
}

fn close(a: &[f32], b: &[f64], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}");
    for (k, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(*x == *y as f32, "{what}[{k}]: pool {x}, VisdynEnv {y}");
    }
}

fn f64s(v: &serde_json::Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

/// What tests/reference_env.py (a plain VisdynEnv per seed + the expert) records.
fn reference_run(sim: &serde_json::Value, seed: u64, n: usize, steps: usize) -> serde_json::Value {
    let out = Command::new(python())
        .arg(repo_root().join("train/tests/reference_env.py"))
        .arg(sim.to_string())
        .arg(seed.to_string())
        .arg(n.to_string())
        .arg(steps.to_string())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn pool_matches_visdyn_env_seeding_autoreset_final_obs() {
    let sim = small_sim(0.5); // 15-step episodes: several autoresets in 40 steps
    let (seed, n, steps) = (11u64, 2usize, 40usize);
    let reference = reference_run(&sim, seed, n, steps);

    let mut pool = EnvPool::new(spec(n, sim)).unwrap();
    let obs = pool.reset(seed).unwrap();
    let mut rewards = vec![Vec::new(); n];
    let mut ends = vec![Vec::new(); n];
    let mut episodes = vec![Vec::new(); n];
    let mut finals = vec![Vec::new(); n];
    let mut nexts = vec![Vec::new(); n];
    for i in 0..n {
        let r = &reference[i];
        close(
            &vecf(&obs.privileged.get(i as i64)),
            &f64s(&r["first_privileged"]),
            "first privileged",
        );
        let img_sum = obs
            .image
            .get(i as i64)
            .to_kind(Kind::Int64)
            .sum(Kind::Int64)
            .int64_value(&[]);
        assert_eq!(
            img_sum,
            r["first_image_sum"].as_i64().unwrap(),
            "env {i} first image"
        );
        assert_eq!(pool.cursors()[i].episode_seed, (seed + i as u64) as i64);
    }
    let mut last = obs;
    for t in 0..steps {
        let actions: Vec<[f32; 3]> = (0..n).map(|i| action(i, t)).collect();
        let s = pool.step(&actions).unwrap();
        for i in 0..n {
            rewards[i].push(s.reward[i]);
            ends[i].push(s.terminated[i] || s.truncated[i]);
            if s.terminated[i] || s.truncated[i] {
                let fo = s.final_obs.as_ref().expect("final obs");
                finals[i].push(vecf(&fo.privileged.get(i as i64)));
                nexts[i].push(vecf(&s.obs.privileged.get(i as i64)));
            }
        }
        for e in &s.episodes {
            episodes[e.env_index].push(e.clone());
        }
        last = s.obs;
    }
    for i in 0..n {
        let r = &reference[i];
        assert_eq!(rewards[i], f64s(&r["rewards"]), "env {i} rewards");
        let want_ends: Vec<bool> = r["ends"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_bool().unwrap())
            .collect();
        assert_eq!(ends[i], want_ends, "env {i} ends");
        let eps = r["episodes"].as_array().unwrap();
        assert!(eps.len() >= 2, "the test wants autoresets");
        assert_eq!(episodes[i].len(), eps.len(), "env {i} episodes");
        for (k, (got, want)) in episodes[i].iter().zip(eps).enumerate() {
            assert_eq!(
                got.seed,
                want["seed"].as_i64().unwrap(),
                "env {i} ep {k} seed"
            );
            assert_eq!(
                got.outcome,
                want["outcome"].as_str().unwrap(),
                "env {i} ep {k} outcome"
            );
            assert_eq!(
                got.episode_return,
                want["return"].as_f64().unwrap(),
                "ep return"
            );
            assert_eq!(got.length, want["steps"].as_i64().unwrap(), "ep length");
            assert_eq!(got.condition, "nominal");
            assert_eq!(got.env_index, i);
            close(&finals[i][k], &f64s(&r["final_privileged"][k]), "final obs");
            close(
                &nexts[i][k],
                &f64s(&r["next_first_privileged"][k]),
                "next episode's first obs",
            );
        }
        close(
            &vecf(&last.privileged.get(i as i64)),
            &f64s(&r["last_privileged"]),
            "last obs",
        );
        let img_sum = last
            .image
            .get(i as i64)
            .to_kind(Kind::Int64)
            .sum(Kind::Int64)
            .int64_value(&[]);
        assert_eq!(
            img_sum,
            r["last_image_sum"].as_i64().unwrap(),
            "env {i} last image"
        );
    }

    // restore: a fresh pool put where this one is (episode seed + replayed actions)
    let cursors = pool.cursors().to_vec();
    assert!(cursors
        .iter()
        .all(|c| !c.actions.is_empty() && c.episode_index >= 2));
    let mut again = EnvPool::new(spec(n, small_sim(0.5))).unwrap();
    again.restore(&cursors).unwrap();
    let a = again.observations();
    let b = pool.observations();
    assert!(a.privileged.equal(&b.privileged) && a.image.equal(&b.image));
    let acts: Vec<[f32; 3]> = (0..n).map(|i| action(i, 99)).collect();
    let (sa, sb) = (again.step(&acts).unwrap(), pool.step(&acts).unwrap());
    assert_eq!(sa.reward, sb.reward);
    assert!(sa.obs.privileged.equal(&sb.obs.privileged));
}

#[test]
fn expert_labels_are_the_scripted_experts_action_on_each_observation() {
    // projectiles early and often, so that the expert dodges within the run
    let sim = serde_json::json!({
        "time_limit_s": 2.0,
        "course": {"num_gates": 1},
        "projectiles": {"first_launch_s": 0.1, "launch_rate_hz": 5.0},
    });
    let (seed, n, steps) = (5u64, 2usize, 60usize);
    let reference = reference_run(&sim, seed, n, steps);

    // without labels: asking is an error, not zeros
    let mut plain = EnvPool::new(spec(1, sim.clone())).unwrap();
    plain.reset(seed).unwrap();
    let e = plain.expert_actions().unwrap_err().to_string();
    assert!(e.contains("expert_labels"), "{e}");
    let e = plain.expert_dodging().unwrap_err().to_string();
    assert!(e.contains("expert_labels"), "{e}");
    plain.close();

    let mut pool = EnvPool::new(PoolSpec {
        expert_labels: true,
        ..spec(n, sim)
    })
    .unwrap();
    pool.reset(seed).unwrap();
    let first = pool.expert_actions().unwrap();
    assert_eq!(first.size(), [n as i64, 3]);
    let dodge_of = |d: &tch::Tensor, i: usize| d.double_value(&[i as i64]) == 1.0;
    let first_dodge = pool.expert_dodging().unwrap();
    assert_eq!(first_dodge.size(), [n as i64]);
    let (mut moving, mut dodges) = (0, 0);
    for i in 0..n {
        close(
            &vecf(&first.get(i as i64)),
            &f64s(&reference[i]["first_expert"]),
            "first label",
        );
        assert_eq!(
            dodge_of(&first_dodge, i),
            reference[i]["first_dodge"].as_bool().unwrap()
        );
    }
    for t in 0..steps {
        let actions: Vec<[f32; 3]> = (0..n).map(|i| action(i, t)).collect();
        pool.step(&actions).unwrap();
        let labels = pool.expert_actions().unwrap();
        let dodging = pool.expert_dodging().unwrap();
        for i in 0..n {
            let got = vecf(&labels.get(i as i64));
            close(&got, &f64s(&reference[i]["experts"][t]), "label");
            moving += (got.iter().map(|x| x * x).sum::<f32>() > 0.25) as usize;
            let want = reference[i]["dodges"][t].as_bool().unwrap();
            assert_eq!(dodge_of(&dodging, i), want, "env {i} step {t}: dodge flag");
            dodges += want as usize;
        }
    }
    assert!(
        moving > steps,
        "the expert flies: {moving} labels above 0.5 m/s"
    );
    assert!(dodges > 0, "the reference run has a dodge to compare");
}

#[test]
fn conditions_are_drawn_per_episode_from_the_weights() {
    let mut s = spec(1, small_sim(0.1));
    s.conditions = vec![("nominal".into(), 0.0), ("wind".into(), 1.0)];
    let mut pool = EnvPool::new(s).unwrap();
    pool.reset(3).unwrap();
    let mut seen = Vec::new();
    for t in 0..12 {
        let out = pool.step(&[action(0, t)]).unwrap();
        seen.extend(out.episodes.into_iter().map(|e| e.condition));
    }
    assert!(seen.len() >= 3);
    assert!(seen.iter().all(|c| c == "wind"), "{seen:?}");
}

#[test]
fn dead_worker_is_an_error_naming_it_not_a_hang() {
    let mut pool = EnvPool::new(spec(2, small_sim(1.0))).unwrap();
    pool.reset(0).unwrap();
    let pid = pool.pids()[1];
    // SAFETY: killing our own child process.
    unsafe {
        libc::kill(pid as i32, libc::SIGKILL);
    }
    std::thread::sleep(Duration::from_millis(100));
    let t0 = Instant::now();
    let err = pool.step(&[action(0, 0), action(1, 0)]).unwrap_err();
    assert!(
        t0.elapsed() < Duration::from_secs(5),
        "took {:?}",
        t0.elapsed()
    );
    match &err {
        EnvError::Died { index, pid: p, .. } => {
            assert_eq!(*index, 1);
            assert_eq!(*p, pid);
        }
        other => panic!("expected Died, got {other}"),
    }
    let msg = err.to_string();
    assert!(msg.contains("worker 1") && msg.contains("died"), "{msg}");
    // the pool is closed: further use is an error, not a hang
    assert!(pool.step(&[action(0, 0), action(1, 0)]).is_err());
}

#[test]
fn a_header_mismatch_is_reported_by_the_worker() {
    let mut s = spec(1, small_sim(1.0));
    s.height = 48; // the sim config says 64
    let err = EnvPool::new(s).err().expect("mismatch must fail");
    let msg = err.to_string();
    assert!(
        msg.contains("worker 0") && msg.contains("header.height"),
        "{msg}"
    );
}

#[test]
fn workers_exit_on_drop() {
    let pool = EnvPool::new(spec(2, small_sim(1.0))).unwrap();
    let pids = pool.pids();
    drop(pool);
    for pid in pids {
        // SAFETY: signal 0 only probes.
        let alive = unsafe { libc::kill(pid as i32, 0) } == 0;
        assert!(!alive, "worker {pid} still alive after drop");
    }
}
