"""Train, validate or test the Siamese head (Lightning CLI).

    python train.py fit --config configs/train_synthetic_cpu.yaml
    python train.py fit --config configs/train_synthetic_cpu.yaml --ckpt_path last.ckpt   # resume
    python train.py fit --config configs/train_ego4d_paper.yaml --model.init_from head.ckpt
    python train.py validate --config configs/train_synthetic_cpu.yaml --ckpt_path best.ckpt

With ``--ckpt_path`` Lightning builds the model from the settings saved in the checkpoint, over
the command line's; to validate trained weights under other model settings (such as
``--model.score.objectness_weight``), pass them as ``--model.init_from`` instead.

Every setting is a flag or a YAML key (``python train.py fit --help``); multi-GPU and multi-node
training are Lightning's strategies (``--trainer.devices``, ``--trainer.num_nodes``,
``--trainer.strategy``).
"""

from __future__ import annotations

import sys

from lightning.pytorch.cli import ArgsType, LightningCLI

from egoloc.data.vq2d import VQ2DDataModule
from egoloc.errors import EgolocError
from egoloc.models.module import SiameseModule


def main(args: ArgsType = None) -> None:
    """Run the Lightning CLI; a bad input ends with one line, not a traceback."""
    try:
        LightningCLI(
            SiameseModule, VQ2DDataModule, args=args, save_config_kwargs={"overwrite": True}
        )
    except EgolocError as e:
        sys.exit(f"train.py: error: {e}")


if __name__ == "__main__":
    main()
