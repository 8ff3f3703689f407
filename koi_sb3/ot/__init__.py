"""The OT reward: features of observations, the Sinkhorn plan against a demo, and an episode's rewards.

Only numpy and POT: ``import koi_sb3.ot`` loads neither gymnasium nor torch.
"""
