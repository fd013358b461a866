"""Scripted experts for LIBERO tasks (privileged state + OSC_POSE)."""
