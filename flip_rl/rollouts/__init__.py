"""rollouts: episodes collected into demo files and stores.

demos.py (scripted-expert demos, ``flip-rl collect``), ray_backend.py (the Ray collection backend),
recovery.py (recovery demos: the policy acts, the scripted expert takes over; ``flip-rl recover``),
finetune.py (collect with the agent → annotate → append to the store → fine-tune; ``flip-rl finetune``).
"""
