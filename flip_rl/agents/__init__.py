"""agents: agent.py, the acting agent (a planner and a plan-conditioned policy behind one TorchRL module)."""
