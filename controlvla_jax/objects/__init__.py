"""Object masks: where they come from, how they are checked and how they look. The simulator's
ground-truth masks live in sim/masks.py.

masks.py          the MaskProvider interface (start / track / masks_for_episode), helpers
files.py          masks the user provides, one file or PNG folder per episode
grounded_sam2.py  Grounding DINO + SAM2 from the object names (torch and transformers load here)
extract.py        a dataset's copy with `observation/object_masks` added (`controlvla masks`)
provenance.py     masks.json: the objects, provider and source digests a mask dataset was made from
tracker.py        masks for a live robot, one tracker per server connection (`serve
                  --segmenter-provider`), and the Grounding DINO + SAM2 command-line options
overlay.py        masks drawn over frames, for checking them by eye (`controlvla overlay`)
"""
