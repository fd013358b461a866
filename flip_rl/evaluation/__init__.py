"""evaluation: how well a policy or an agent acts.

closed_loop.py (closed-loop LIBERO episodes of an agent, resumable, in parallel workers), dispatch.py
(``flip-rl eval``: offline, closed loop or on oracle plans), policy_diagnostics.py (a policy against its
demos, offline).
"""
