"""PyTorch reference for the trainer's pure functions (train/src/ppo.rs), with
CleanRL ppo_continuous_action.py's formulas on a fixed batch.

Writes ``train/tests/fixtures/ppo_parity.json``; ``--verify`` recomputes and
checks the committed file instead (exit 1 on a difference).

- GAE: CleanRL's loop verbatim (``dones[t]`` is the flag that came with obs t,
  ``next_done`` the last step's), with truncated episodes bootstrapped from the
  value of their final observation folded into the reward
  (``r + gamma * V(final_obs)``, as SB3 does), which is what ``gae()`` does;
- the PPO loss (clipped ratio, clipped value loss, entropy, advantage
  normalization, approx_kl, clipfrac);
- the Gaussian log-prob and entropy (``torch.distributions.Normal``);
- ``torch.optim.Adam(eps=1e-5)`` for a few steps and ``clip_grad_norm_``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from torch.distributions.normal import Normal

OUT = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "ppo_parity.json"


def cleanrl_gae(rewards, values, cleanrl_dones, next_value, next_done, gamma, gae_lambda):
    num_steps = rewards.shape[0]
    advantages = torch.zeros_like(rewards)
    lastgaelam = 0
    for t in reversed(range(num_steps)):
        if t == num_steps - 1:
            nextnonterminal = 1.0 - next_done
            nextvalues = next_value
        else:
            nextnonterminal = 1.0 - cleanrl_dones[t + 1]
            nextvalues = values[t + 1]
        delta = rewards[t] + gamma * nextvalues * nextnonterminal - values[t]
        advantages[t] = lastgaelam = delta + gamma * gae_lambda * nextnonterminal * lastgaelam
    return advantages, advantages + values


def cleanrl_loss(newlogprob, oldlogprob, mb_advantages, newvalue, oldvalue, returns, entropy, c):
    logratio = newlogprob - oldlogprob
    ratio = logratio.exp()
    with torch.no_grad():
        old_approx_kl = (-logratio).mean()
        approx_kl = ((ratio - 1) - logratio).mean()
        clipfrac = ((ratio - 1.0).abs() > c["clip_coef"]).float().mean()
    if c["norm_adv"]:
        mb_advantages = (mb_advantages - mb_advantages.mean()) / (mb_advantages.std() + 1e-8)
    pg_loss1 = -mb_advantages * ratio
    pg_loss2 = -mb_advantages * torch.clamp(ratio, 1 - c["clip_coef"], 1 + c["clip_coef"])
    pg_loss = torch.max(pg_loss1, pg_loss2).mean()
    if c["clip_vloss"]:
        v_loss_unclipped = (newvalue - returns) ** 2
        v_clipped = oldvalue + torch.clamp(newvalue - oldvalue, -c["clip_coef"], c["clip_coef"])
        v_loss_clipped = (v_clipped - returns) ** 2
        v_loss = 0.5 * torch.max(v_loss_unclipped, v_loss_clipped).mean()
    else:
        v_loss = 0.5 * ((newvalue - returns) ** 2).mean()
    entropy_loss = entropy.mean()
    loss = pg_loss - c["ent_coef"] * entropy_loss + v_loss * c["vf_coef"]
    return {
        "loss": loss.item(),
        "pg_loss": pg_loss.item(),
        "v_loss": v_loss.item(),
        "entropy": entropy_loss.item(),
        "approx_kl": approx_kl.item(),
        "old_approx_kl": old_approx_kl.item(),
        "clipfrac": clipfrac.item(),
    }


def flat(t: torch.Tensor) -> list:
    return [float(x) for x in t.detach().reshape(-1).tolist()]


def generate() -> dict:
    g = torch.Generator().manual_seed(1234)
    T, N = 9, 3
    gamma, lam = 0.99, 0.95
    rewards = torch.randn(T, N, generator=g)
    values = torch.randn(T, N, generator=g)
    ends = torch.rand(T, N, generator=g) < 0.25
    truncated = ends & (torch.rand(T, N, generator=g) < 0.5)
    final_values = torch.where(truncated, torch.randn(T, N, generator=g), torch.zeros(T, N))
    last_values = torch.randn(N, generator=g)
    cleanrl_dones = torch.zeros(T, N)
    cleanrl_dones[1:] = ends[:-1].float()
    cleanrl_dones[0] = (torch.rand(N, generator=g) < 0.5).float()  # unused by GAE
    adv, ret = cleanrl_gae(
        rewards + gamma * final_values * truncated.float(),
        values,
        cleanrl_dones,
        last_values,
        ends[-1].float(),
        gamma,
        lam,
    )
    gae_case = {
        "t_steps": T,
        "n_envs": N,
        "gamma": gamma,
        "gae_lambda": lam,
        "rewards": flat(rewards),
        "values": flat(values),
        "ends": [bool(x) for x in ends.reshape(-1).tolist()],
        "truncated": [bool(x) for x in truncated.reshape(-1).tolist()],
        "final_values": flat(final_values),
        "last_values": flat(last_values),
        "advantages": flat(adv),
        "returns": flat(ret),
    }

    B, A = 16, 3
    mean_old = torch.randn(B, A, generator=g)
    log_std_old = torch.full((A,), -0.5)
    actions = mean_old + log_std_old.exp() * torch.randn(B, A, generator=g)
    mean_new = mean_old + 0.3 * torch.randn(B, A, generator=g)
    log_std_new = log_std_old + 0.1 * torch.randn(A, generator=g)
    dist_old = Normal(mean_old, log_std_old.exp().expand_as(mean_old))
    dist_new = Normal(mean_new, log_std_new.exp().expand_as(mean_new))
    old_logprob = dist_old.log_prob(actions).sum(1)
    new_logprob = dist_new.log_prob(actions).sum(1)
    entropy = dist_new.entropy().sum(1)
    advantages = torch.randn(B, generator=g) * 2.0
    old_value = torch.randn(B, generator=g)
    new_value = old_value + 0.5 * torch.randn(B, generator=g)
    returns = torch.randn(B, generator=g)
    loss_cases = []
    for clip_vloss in (True, False):
        for norm_adv in (True, False):
            c = {
                "clip_coef": 0.2,
                "clip_vloss": clip_vloss,
                "ent_coef": 0.01,
                "vf_coef": 0.5,
                "norm_adv": norm_adv,
            }
            loss_cases.append(
                {
                    "coefs": c,
                    "expected": cleanrl_loss(
                        new_logprob,
                        old_logprob,
                        advantages,
                        new_value,
                        old_value,
                        returns,
                        entropy,
                        c,
                    ),
                }
            )
    loss_case = {
        "batch": B,
        "action_dim": A,
        "actions": flat(actions),
        "mean_new": flat(mean_new),
        "log_std_new": flat(log_std_new),
        "mean_old": flat(mean_old),
        "log_std_old": flat(log_std_old),
        "old_logprob": flat(old_logprob),
        "new_logprob": flat(new_logprob),
        "entropy": flat(entropy),
        "advantages": flat(advantages),
        "old_value": flat(old_value),
        "new_value": flat(new_value),
        "returns": flat(returns),
        "cases": loss_cases,
    }

    # Adam (eps 1e-5, as CleanRL) + clip_grad_norm_ over two parameters, 5 steps
    p0 = torch.randn(4, 3, generator=g)
    p1 = torch.randn(5, generator=g)
    grads = [(torch.randn(4, 3, generator=g), torch.randn(5, generator=g)) for _ in range(5)]
    a = p0.clone().requires_grad_(True)
    b = p1.clone().requires_grad_(True)
    opt = torch.optim.Adam([a, b], lr=3e-3, eps=1e-5)
    norms = []
    for g0, g1 in grads:
        opt.zero_grad()
        a.grad = g0.clone()
        b.grad = g1.clone()
        norms.append(float(torch.nn.utils.clip_grad_norm_([a, b], 1.0)))
        opt.step()
    adam_case = {
        "lr": 3e-3,
        "eps": 1e-5,
        "max_grad_norm": 1.0,
        "p0": flat(p0),
        "p1": flat(p1),
        "grads0": [flat(x[0]) for x in grads],
        "grads1": [flat(x[1]) for x in grads],
        "norms": norms,
        "final_p0": flat(a),
        "final_p1": flat(b),
    }
    return {
        "generator": "train/parity/gen_ppo_fixture.py",
        "torch": torch.__version__,
        "gae": gae_case,
        "loss": loss_case,
        "adam": adam_case,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--verify", action="store_true", help="check the committed fixture")
    args = ap.parse_args()
    data = generate()
    if args.verify:
        old = json.loads(OUT.read_text())
        old.pop("torch", None)
        new = dict(data)
        new.pop("torch", None)
        if old != new:
            print(f"{OUT}: differs from the reference (rerun without --verify)", file=sys.stderr)
            return 1
        print(f"{OUT}: matches the reference")
        return 0
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(data, indent=1) + "\n")
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
