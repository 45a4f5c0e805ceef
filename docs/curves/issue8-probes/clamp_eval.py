"""Acting with the budget input floored at 0 (an exhausted budget), against acting as trained,
on one checkpoint, same seeds: does the policy after its first violation still run and fall?"""
import sys, numpy as np, torch
torch.set_num_threads(1)
from aegis.run import load_agent, load_task_data
from aegis.evaluation import evaluate, reward_return_range
cfg, agent = load_agent(sys.argv[1], "cpu")
episodes = int(sys.argv[2]) if len(sys.argv) > 2 else 10
data = load_task_data(cfg)
rr = reward_return_range(data.dataset, cfg.gamma)
class Floored:
    def decide(self, obs, budgets):
        return agent.decide(obs, np.maximum(budgets, 0.0))
for name, pol in (("as trained", agent), ("floored at 0", Floored())):
    torch.manual_seed(0); agent.sample_generator.manual_seed(0) if hasattr(agent.sample_generator, "manual_seed") else None
    rep = evaluate(pol, data.task, [2.0], episodes, cfg.gamma, cfg.seed, rr)
    r = rep.for_budget(2.0)
    print(f"{name:13s}: FR {np.mean(r.feasible):.2f}  length {r.length.mean():.0f}  falls {np.mean(r.terminated):.2f}  "
          f"cost (disc) {r.cost_return.mean():.2f}  cost (undisc) {r.cost_return_undiscounted.mean():.1f}  "
          f"reward (undisc) {r.reward_return_undiscounted.mean():.0f}  first violation {np.median(r.first_violation):.0f}  "
          f"CRR {rep.summary(2.0).crr:.3f}")
