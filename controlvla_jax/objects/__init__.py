"""Object masks: where they come from and how they look.

masks.py     the MaskProvider interface (start / track / masks_for_episode), helpers
sim.py       ground truth from MuJoCo segmentation (used by sim.env)
files.py     masks the user provides, one file or PNG folder per episode
overlay.py   masks drawn over frames, for checking them by eye (`controlvla overlay`)
"""
