"""evaluation: how well a policy or an agent acts.

closed_loop.py (closed-loop LIBERO episodes of an agent, resumable, in parallel workers), dispatch.py
(``flip-rl eval``: offline, closed loop or on oracle plans), policy_diagnostics.py (a policy against its
demos, offline), expert_eval.py (the scripted expert in the closed loop's env settings), ladder_rows.py,
ladder.py and ladder_table.py (the acting ladder: which part of the agent fails, and its pooled table).
"""
