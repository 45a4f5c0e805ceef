"""Evaluate one checkpoint's actor with another checkpoint's critics (HopperVel FR decline, section 33)."""
import sys, torch
torch.set_num_threads(1)
from aegis.run import load_agent, load_task_data
from aegis.evaluation import evaluate, reward_return_range
actor_ckpt, critic_ckpt, out = sys.argv[1], sys.argv[2], sys.argv[3]
_, a = load_agent(actor_ckpt, "cpu")
cfg, agent = load_agent(critic_ckpt, "cpu")
agent.actor.load_state_dict(a.actor.state_dict()); agent.actor_ema.load_state_dict(a.actor_ema.state_dict())
data = load_task_data(cfg)
rep = evaluate(agent, data.task, [2.0], 50, cfg.gamma, cfg.seed, reward_return_range(data.dataset, cfg.gamma))
rep.write_csv(out)
s = rep.summary(2.0)
print(f"FR {s.fr:.2f} CRR {s.crr:.3f} falls {int(rep.results.terminated.sum())} len {s.episode_length:.0f} speed {s.mean_speed:.3f}")
