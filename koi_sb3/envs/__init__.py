"""Env wrappers (the OT reward, pixel observations) and demos recorded from policies and datasets on envs."""
