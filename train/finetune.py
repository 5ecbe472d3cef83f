"""Fine-tune ELWM, its physics decoders and the training scenes' time fields end to end through the simulator.

Run: ``.venv/bin/python train/finetune.py [--elwm runs/elwm] [--physics runs/physics] [--fields runs/fields]
[--out runs/finetune] [--steps 120] [--quick]`` (the same as ``pcntf train finetune``; about 15 min on 2 cores).

Success looks like: ``OUT/losses.png`` shows the time-to-go term falling from batch to batch while the consistency
and Eikonal terms stay near their first values; ``OUT/finetune.json`` names the checkpoints it started from;
``pcntf eval nav --suite terrain --methods pcntf,pcntf-ft`` then compares PC-NTF before and after on the same
episodes.
"""

from __future__ import annotations

import sys

from pcntf_warp.cli import main

if __name__ == "__main__":
    sys.exit(main(["train", "finetune", *sys.argv[1:]]))
