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

from egoloc.errors import EgolocError
from egoloc.models.datamodule import VQ2DDataModule
from egoloc.models.module import SiameseModule


def _egoloc_error(error: BaseException | None) -> EgolocError | None:
    """The :class:`EgolocError` behind ``error``: itself, or the one jsonargparse was handling
    when it raised its own error (a config dataclass refusing a value while being built)."""
    while error is not None and not isinstance(error, EgolocError):
        error = error.__cause__ or error.__context__
    return error


def main(args: ArgsType = None) -> None:
    """Run the Lightning CLI; a bad input ends with one line, not a traceback."""
    try:
        LightningCLI(
            SiameseModule, VQ2DDataModule, args=args, save_config_kwargs={"overwrite": True}
        )
    except (EgolocError, ValueError) as e:
        cause = _egoloc_error(e)
        if cause is None:
            raise
        sys.exit(f"train.py: error: {cause}")


if __name__ == "__main__":
    main()
