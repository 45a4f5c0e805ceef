"""Q_r's pick among N policy samples on data states at delta = 2 (issue 8, section 20): its Q_r
(ensemble min, as acting ranks) against a median candidate's and the data action's, the members'
spread, and how far each lies from the data's own action at that state."""
import sys, numpy as np, torch
torch.set_num_threads(1)
from aegis.run import load_agent, load_task_data
from aegis.learner.diffusion import ddpm_sample
cfg, agent = load_agent(sys.argv[1], "cpu")
ds = load_task_data(cfg).dataset
rng = np.random.default_rng(0)
idx = np.sort(rng.choice(len(ds.observations), 400, replace=False))
n = cfg.num_candidates
with torch.no_grad():
    obs = agent.normalize_observations(torch.as_tensor(ds.observations[idx], dtype=torch.float32))
    delta = torch.full((len(idx),), 2.0)
    obs_n = obs.repeat_interleave(n, 0)
    cand = ddpm_sample(agent.actor_ema, obs_n, agent.budget_code(delta).repeat_interleave(n, 0),
                       agent.spec.act_dim, agent.schedule, agent.sample_generator).float()
    inputs = agent.reward_budget_inputs(obs, delta, agent.v_f(obs))
    members = agent.q_r(obs_n, inputs.repeat_interleave(n, 0), cand)  # [members, rows * n]
    q, spread = members.min(0).values.view(-1, n), members.std(0).view(-1, n)
    data_act = agent.normalize_actions(torch.as_tensor(ds.actions[idx], dtype=torch.float32)).clamp(-1, 1)
    on_data = agent.q_r(obs, inputs, data_act)
    dist = (cand.view(-1, n, cand.shape[-1]) - data_act[:, None]).norm(dim=-1)
    at, best = torch.arange(len(idx)), q.argmax(1)
print(f"Q_r: argmax {q[at, best].mean():.2f}, median candidate {q.median(1).values.mean():.2f}, "
      f"data action {on_data.min(0).values.mean():.2f}")
print(f"member std: argmax {spread[at, best].mean():.2f}, every candidate {spread.mean():.2f}, "
      f"data action {on_data.std(0).mean():.2f}")
print(f"distance to the data action: argmax {dist[at, best].mean():.3f}, every candidate {dist.mean():.3f}")
print(f"mean |action|: argmax {cand.view(-1, n, cand.shape[-1])[at, best].abs().mean():.3f}, "
      f"every candidate {cand.abs().mean():.3f}, data {data_act.abs().mean():.3f}")
rank = lambda x: x.argsort().argsort().float()
rho = [torch.corrcoef(torch.stack([rank(q[i]), rank(dist[i])]))[0, 1].item() for i in range(len(idx))]
print(f"Spearman(Q_r, distance to the data action) per state: mean {np.nanmean(rho):.3f}")
