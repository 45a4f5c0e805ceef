"""V_r at negative budgets, where Q_r's targets query it (delta' = (delta - c)/gamma < 0 for a costly
row at delta < c) but no row is ever trained; against V_r at 0, which eq. 10 makes equivalent when
V_f > 0 (the penalty fires at every later step either way)."""
import sys, numpy as np, torch
torch.set_num_threads(1)
from aegis.run import load_agent, load_task_data
cfg, agent = load_agent(sys.argv[1], "cpu")
data = load_task_data(cfg); ds = data.dataset
rng = np.random.default_rng(0); idx = rng.choice(len(ds.costs), 5000, replace=False)
o, _ = agent._raw(ds.observations[idx], ds.actions[idx])
with torch.no_grad():
    vf = agent.v_f(o)
    print(f"V_f > 0 on {float((vf > 0).float().mean()):.3f} of states; the budget sampler's draws < 1: {float((agent.sample_budgets(100000) < 1).float().mean()):.3f}")
    for d in (-20.0, -5.0, -1.0, -0.5, 0.0, 0.5, 2.0, 10.0):
        delta = torch.full((len(idx),), d)
        v = agent.v_r(o, agent.reward_budget_inputs(o, delta))
        print(f"V_r(s, {d:6.1f}) mean {v.mean():8.2f}  p10 {v.quantile(0.1):8.2f}  p90 {v.quantile(0.9):8.2f}")
    print(f"exhausted-budget value (r - n)/(1 - gamma) at the data's mean reward: {(float(ds.rewards.mean()) * agent.reward_scale if hasattr(agent, 'reward_scale') else float('nan')):.3f} per step")
