"""One-step fidelity of the diffusion policy on data states (HopperVel): restore each data state in
MuJoCo, act once with the policy's own sample at budget delta, and read the step's cost. The data's
own action replayed checks the restore (its cost must match the dataset's)."""
import sys, numpy as np, torch
torch.set_num_threads(1)
from aegis.run import load_agent, load_task_data
from aegis.envs.tasks import make_env
cfg, agent = load_agent(sys.argv[1], "cpu")
agent.cfg = cfg = cfg.replace(num_candidates=int(sys.argv[2]) if len(sys.argv) > 2 else 1)
data = load_task_data(cfg)
ds = data.dataset
obs, act, cost = ds.observations, ds.actions, ds.costs
rng = np.random.default_rng(1)
idx = rng.choice(len(cost), 1000, replace=False)
env = make_env(data.task); env.reset(seed=0); u = env.unwrapped
def step_cost(o, a):
    qpos = np.concatenate([[0.0], o[:5]]); qvel = o[5:11]
    u.set_state(qpos, qvel)
    _, _, term, _, info = env.step(a)
    return info["cost"], term
replay = np.array([step_cost(obs[i], act[i])[0] for i in idx])
print(f"restore check: replayed data action cost {replay.mean():.3f} vs dataset {cost[idx].mean():.3f}, agree {np.mean(replay == cost[idx]):.3f}")
for d in (0.25, 2.0, 20.0, 80.0):
    acts = agent.decide(obs[idx], np.full(len(idx), d)).actions
    c = np.array([step_cost(obs[i], a) for i, a in zip(idx, acts)])
    print(f"delta {d:5.2f}: policy sample (N={cfg.num_candidates}) cost {c[:,0].mean():.3f}, falls {c[:,1].mean():.3f}")
# 25-step rollouts from data states at a fixed budget (no tracking: only the conditioning differs)
H = 25
ends = np.logical_or(ds.terminals, ds.timeouts)
ok = [i for i in idx[:300] if not ends[i:i + H].any() and i + H < len(cost)]
data_c = np.array([cost[i:i + H].sum() for i in ok])
print(f"{len(ok)} states, the data's own next {H} steps: cost {data_c.mean():.2f}")
for d in (0.25, 80.0):
    tot = []
    for i in ok:
        o = obs[i]; qpos = np.concatenate([[0.0], o[:5]]); u.set_state(qpos, o[5:11]); c = 0.0
        for t in range(H):
            a = agent.decide(o[None], np.array([d])).actions[0]
            o, _, term, _, info = env.step(a); c += info["cost"]
            if term: break
        tot.append(c)
    print(f"delta {d:5.2f}: policy's next {H} steps: cost {np.mean(tot):.2f}")
