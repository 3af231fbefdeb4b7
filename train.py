"""Train, validate or test the Siamese head (Lightning CLI).

    python train.py fit --config configs/train_synthetic_cpu.yaml
    python train.py fit --config configs/train_synthetic_cpu.yaml --ckpt_path last.ckpt   # resume
    python train.py fit --config configs/train_ego4d_paper.yaml --model.init_from head.ckpt
    python train.py validate --config configs/train_synthetic_cpu.yaml --ckpt_path best.ckpt
    python train.py test --config configs/train_synthetic_cpu.yaml --ckpt_path best.ckpt

``test`` logs the per-frame figures of the test split and then the official VQ2D metrics
(``test/tAP``, ``test/tAP25``, ``test/stAP``, ``test/stAP25``, ``test/success``,
``test/recovery``) of the one-pass retrieval over its sources, with the VQ3D pipeline's
selection (:func:`egoloc.pipeline.default_peaks`); its score caches and challenge files go to
``<trainer.default_root_dir>/vq2d_test/`` (:mod:`egoloc.retrieval.evaluate`).

With ``--ckpt_path`` Lightning builds the model from the settings saved in the checkpoint, over
the command line's; to validate trained weights under other model settings (such as
``--model.score.objectness_weight``), pass them as ``--model.init_from`` instead.

Every setting is a flag or a YAML key (``python train.py fit --help``).

Several processes: ``--trainer.devices N --trainer.strategy ddp`` (GPUs with NCCL, or CPU
processes with gloo; ``--trainer.num_nodes`` for several machines). Each process fills its share
of the feature cache, trains on its part of each epoch and validates its part of the frames,
whose figures are pooled; one checkpoint is written, and ``--ckpt_path`` resumes the same way.
A process that fails (a bad file, a damaged cache entry) ends them all: one line naming the
file, ``process R of N:`` before it, and status 1 (:class:`EndTogether`).
Refused with one line: ``ddp_spawn``, ``ddp_notebook`` and the other strategies that spawn or
fork their processes, and more devices than the machine has (on a CPU, one process per core).
Mixed precision: ``--trainer.precision bf16-mixed`` (a CPU, recent GPUs) or ``16-mixed`` (GPUs);
the frozen detector runs under it too, the cache stays in its ``cache_dtype``.

Before it runs, every data source is checked (:mod:`egoloc.data.validate`; the table is logged)
and a split without one usable query is refused with the frame pattern and the first missing
file. A source that is a missing synthetic world of ``configs/synthetic_worlds.yaml`` is made
first.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from lightning import LightningModule, Trainer
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.cli import ArgsType, LightningArgumentParser, LightningCLI

from egoloc.cli import setup_logging
from egoloc.data.ego4d.vq2d import load_vq2d
from egoloc.data.validate import validate_vq2d
from egoloc.data.vq2d import VQ2DSource
from egoloc.errors import EgolocError, InputError
from egoloc.models.datamodule import VQ2DDataModule
from egoloc.models.detector import DetectorConfig
from egoloc.models.detector_train import DetectorRecipe, train_rounds
from egoloc.models.module import CropConfig, SiameseModule
from egoloc.pipeline import default_peaks
from egoloc.retrieval.evaluate import VQ2DTestMetrics

log = logging.getLogger("egoloc.train")

WORLDS = Path(__file__).resolve().parent / "configs" / "synthetic_worlds.yaml"
"""The synthetic worlds a missing data source may be: ``{folder: {seed, settings}}``."""


def make_missing_world(spec: str, worlds: Path = WORLDS) -> None:
    """Make the synthetic world ``spec`` names when it is missing and ``worlds`` lists it."""
    import yaml

    if Path(spec).exists() or not worlds.is_file():
        return
    listed = {Path(k): v for k, v in (yaml.safe_load(worlds.read_text()) or {}).items()}
    entry = listed.get(Path(spec))
    if entry is None:
        return
    from egoloc.data.synthetic.export import generate_world
    from egoloc.data.synthetic.settings import WorldSettings

    log.info("%s is missing: making it (seed %s; listed in %s)", spec, entry["seed"], worlds)
    generate_world(spec, int(entry["seed"]), WorldSettings(**entry["settings"]))


def check_data(data: VQ2DDataModule, splits: tuple[str, ...], worlds: Path = WORLDS) -> None:
    """Make the missing synthetic worlds among the sources of ``splits``, log the checks of each
    source and refuse a split none of whose queries is usable."""
    for split in splits:
        specs = data.sources[split]
        usable = 0
        reports = []
        for spec in specs:
            make_missing_world(spec, worlds)
            source = VQ2DSource.parse(spec, data.frames_root, data.frame_pattern)
            report = validate_vq2d(load_vq2d(source.annotations), source.frames, str(spec))
            level = logging.INFO if report.ok else logging.WARNING
            log.log(level, "%s split, %s:\n%s", split, spec, report.table())
            usable += report.usable()[0]
            reports.append(report)
        if reports and usable == 0:
            reports[0].refuse(f"training ({split} split: no usable query)")


def make_missing_detector(
    recipe: DetectorRecipe, detector: DetectorConfig, crop: CropConfig, accelerator: Any
) -> None:
    """Train the detector of ``recipe`` (architecture ``detector``, the appearance loss's crops
    ``crop``) when ``detector.weights`` names a missing file, on the device ``accelerator``
    names (its first GPU, or the CPU), after making its missing synthetic worlds
    (:func:`make_missing_world`); an existing file must be the one these rounds made.

    Raises:
        InputError: ``weights`` is not a file path, or the file was made otherwise.
    """
    import torch

    weights = detector.weights
    if weights is None or weights == "coco" or weights.startswith("asset:"):
        raise InputError(
            "model.detector", "weights", "a file path for detector_training to write", weights
        )
    path = Path(weights)
    if path.is_file():
        recipe.trained(path)
        return
    for spec in [*recipe.train, *recipe.val]:
        make_missing_world(spec)
    gpu = accelerator in ("gpu", "cuda") or (accelerator == "auto" and torch.cuda.is_available())
    log.info("%s is missing: training it (detector_training, %d rounds)", path, len(recipe.rounds))
    train_rounds(
        dataclasses.replace(detector, weights=None), recipe, path, crop, "cuda" if gpu else "cpu"
    )


def _settings(section: Any) -> dict[str, Any]:
    """A parsed config section (a jsonargparse Namespace, or a dict) as a dict."""
    return section.as_dict() if hasattr(section, "as_dict") else dict(section)


PROCESS_STARTS = ("spawn", "fork", "forkserver")
"""Strategies that start their processes so (``ddp_spawn``, ``ddp_notebook``, ``ddp_fork`` ...)
are refused: the script's own relaunch (``ddp``) is the tested one, and a spawned process gets
the model by pickling, the frozen detector's weights included."""


def available_devices(accelerator: str) -> tuple[int, str]:
    """How many devices of ``accelerator`` this machine has, and what they are: its CPU cores
    for ``"cpu"`` (one process each), its GPUs otherwise."""
    import torch

    if accelerator == "cpu" or (accelerator == "auto" and not torch.cuda.is_available()):
        return len(os.sched_getaffinity(0)), "CPU cores"
    return torch.cuda.device_count(), "GPUs"


def check_trainer(accelerator: Any, devices: Any, strategy: Any) -> None:
    """Refuse, before anything starts, more ``--trainer.devices`` than the machine has and a
    strategy that starts its processes by spawning or forking (:data:`PROCESS_STARTS`).

    Raises:
        InputError: naming the setting.
    """
    from lightning.pytorch.strategies import StrategyRegistry

    if isinstance(strategy, str) and strategy in StrategyRegistry:
        start = StrategyRegistry[strategy]["init_params"].get("start_method")
        if start in PROCESS_STARTS:
            raise InputError(
                "trainer",
                "strategy",
                f'"ddp" or "auto" (strategies that {start} their processes are not supported: '
                "their processes get the model pickled)",
                strategy,
            )
    if not isinstance(accelerator, str):
        return  # an Accelerator object: its own checks
    asked: int | None = None  # devices as a count, or a list of device indices
    if isinstance(devices, int) or (isinstance(devices, str) and devices.isdigit()):
        asked = int(devices)
    elif isinstance(devices, list | tuple) and devices:
        asked = max(int(d) for d in devices) + 1
    have, what = available_devices(accelerator)
    if asked is not None and asked > have:
        raise InputError(
            "trainer", "devices", f"at most {have} (the {what} of this machine)", devices
        )


class _CLI(LightningCLI):
    """Lightning's CLI with :func:`check_trainer` before the trainer is made and
    :func:`check_data` before the run; a test run also gets the official VQ2D metrics
    (:class:`egoloc.retrieval.evaluate.VQ2DTestMetrics`)."""

    def add_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
        parser.add_argument(
            "--detector_training",
            type=DetectorRecipe | None,
            default=None,
            help="fit: train the detector first when model.detector.weights names a missing "
            "file (egoloc.models.detector_train.DetectorRecipe)",
        )

    def before_instantiate_classes(self) -> None:
        config = self.config[self.subcommand] if self.subcommand else self.config
        trainer = config["trainer"]
        check_trainer(trainer["accelerator"], trainer["devices"], trainer["strategy"])
        recipe = config.get("detector_training")
        if self.subcommand == "fit" and recipe is not None:
            model = config["model"]
            make_missing_detector(
                DetectorRecipe(**_settings(recipe)),
                DetectorConfig(**_settings(model["detector"])),
                CropConfig(**_settings(model["crop"])),
                trainer["accelerator"],
            )

    def before_fit(self) -> None:
        check_data(self.datamodule, ("train", "val"))

    def before_validate(self) -> None:
        check_data(self.datamodule, ("val",))

    def before_test(self) -> None:
        check_data(self.datamodule, ("test",))
        data = self.datamodule
        sources = [
            VQ2DSource.parse(s, data.frames_root, data.frame_pattern) for s in data.sources["test"]
        ]
        trainer: Any = self.trainer  # Trainer.callbacks is set at run time, not declared
        work = Path(trainer.default_root_dir) / "vq2d_test"
        trainer.callbacks.append(VQ2DTestMetrics(sources, work, default_peaks()))


class EndTogether(Callback):
    """Ends the processes of a run together when one of them fails (``ddp`` starts the others
    from process 0 by running this script again; they wait for each other in collectives).

    :meth:`on_exception` records where the failure is: this process's rank and the processes
    it started. :func:`main` then writes the failure's one line, ``process R of N:`` before it,
    and process 0 ends the others at once: left alone they would wait for it in a collective
    (NCCL) or print the backend's traceback once it is gone (gloo). Process 0 failing because
    another process ended first (gloo: "Connection closed by peer") ends with status 1 and
    nothing more: the other has written why. A process other than 0 failing first ends the
    run by ending itself: gloo fails process 0 at its next collective, and Lightning kills it
    within 5 s otherwise (its observer of the processes it started).
    """

    def __init__(self) -> None:
        self.rank = 0
        self.world_size = 1
        self.started: list[subprocess.Popen[bytes]] = []

    def on_exception(
        self, trainer: Trainer, pl_module: LightningModule, exception: BaseException
    ) -> None:
        self.rank, self.world_size = trainer.global_rank, trainer.world_size
        self.started = list(getattr(trainer.strategy.launcher, "procs", []))

    def where(self) -> str:
        """``"process R of N: "`` when the failure was in a run of several processes."""
        return f"process {self.rank} of {self.world_size}: " if self.world_size > 1 else ""

    def another_failed(self, grace: float = 5.0) -> bool:
        """Whether a process this one started has ended with a non-zero status (each is given
        until ``grace`` seconds from now to end: one that failed is ending)."""
        deadline = time.monotonic() + grace
        for proc in self.started:
            try:
                if proc.wait(timeout=max(deadline - time.monotonic(), 0.0)) != 0:
                    return True
            except subprocess.TimeoutExpired:
                continue
        return False

    def end_others(self) -> None:
        """Kill the processes this one started and wait for their end (SIGKILL: one blocked in
        a collective does not end on SIGTERM)."""
        for proc in self.started:
            if proc.poll() is None:
                proc.kill()
        for proc in self.started:
            proc.wait()


def _egoloc_error(error: BaseException | None) -> EgolocError | None:
    """The :class:`EgolocError` behind ``error``: itself, or the one jsonargparse was handling
    when it raised its own error (a config dataclass refusing a value while being built)."""
    while error is not None and not isinstance(error, EgolocError):
        error = error.__cause__ or error.__context__
    return error


def main(args: ArgsType = None) -> None:
    """Run the Lightning CLI; a bad input ends with one line, not a traceback, and under
    several processes ends them all (:class:`EndTogether`)."""
    setup_logging()
    together = EndTogether()
    try:
        _CLI(
            SiameseModule,
            VQ2DDataModule,
            args=args,
            save_config_kwargs={"overwrite": True},
            trainer_defaults={"callbacks": [together]},
        )
    except Exception as e:
        cause = _egoloc_error(e) if isinstance(e, EgolocError | ValueError) else None
        if cause is not None:
            sys.stderr.write(f"train.py: error: {together.where()}{cause}\n")
        elif not together.another_failed():  # a bug: its traceback, once the others are ended
            together.end_others()
            raise
        together.end_others()  # (another failed first: it has written why)
        sys.exit(1)


if __name__ == "__main__":
    main()
