"""What eq. 24's mask 1{Q_f <= max(delta, V_f)} admits on the data at small budgets: the share of
rows it passes and the immediate cost / x-velocity / realized discounted cost-to-go of those rows."""
import sys, numpy as np, torch
torch.set_num_threads(1)
from aegis.run import load_agent, load_task_data
cfg, agent = load_agent(sys.argv[1], "cpu")
data = load_task_data(cfg)
ds = data.dataset
n = len(ds.rewards) if hasattr(ds, "rewards") else None
arr = {k: getattr(ds, k) for k in ("observations", "actions", "costs", "terminals", "timeouts") if hasattr(ds, k)}
obs, act, cost = arr["observations"], arr["actions"], arr["costs"]
ends = np.logical_or(arr["terminals"], arr["timeouts"])
G = np.zeros(len(cost)); acc = 0.0
for t in range(len(cost) - 1, -1, -1):
    if ends[t]: acc = 0.0
    acc = cost[t] + cfg.gamma * acc; G[t] = acc
rng = np.random.default_rng(0)
idx = rng.choice(len(cost), 20000, replace=False)
o, a = agent._raw(obs[idx], act[idx])
with torch.no_grad():
    qf = agent.q_f(o, a).mean(0); vf = agent.v_f(o)
vx = obs[idx, 5]
print(f"all rows: cost {cost[idx].mean():.3f}  vx {vx.mean():.3f}  G_c {G[idx].mean():.2f}  Q_f {qf.mean():.2f}  V_f {vf.mean():.2f}")
for d in (0.25, 1.0, 2.0, 5.0, 20.0):
    m = (qf <= torch.clamp(torch.full_like(vf, d), min=vf)).numpy() if False else (qf <= torch.maximum(torch.full_like(vf, d), vf)).numpy()
    print(f"delta {d:5.2f}: passes {m.mean():.3f}  cost {cost[idx][m].mean():.3f}  vx {vx[m].mean():.3f}  G_c {G[idx][m].mean():.2f}  (rows with cost 1: {m[cost[idx] > 0].mean():.3f} pass)")
print("weighted as eq. 23 imitates them (w = exp(beta A) on passing rows, clipped):")
for d in (0.25, 1.0, 2.0, 5.0, 20.0):
    delta = torch.full((len(idx),), d)
    feas, adv, w = agent.denoising_weights(o, a, delta)
    w = w.numpy(); c = cost[idx]
    ess = w.sum() ** 2 / (len(w) * (w ** 2).sum())
    print(f"delta {d:5.2f}: weighted cost {np.average(c, weights=w):.3f}  weighted vx {np.average(vx, weights=w):.3f}  "
          f"weight share of cost-1 rows {w[c > 0].sum() / w.sum():.3f}  ess {ess:.3f}  clipped {np.mean(w >= 99.9):.3f}  mean A cost1 {adv.numpy()[c > 0].mean():.2f} cost0 {adv.numpy()[c == 0].mean():.2f}")
