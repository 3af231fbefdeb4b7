"""docs/RESULTS.md from the JSON files the benchmarks wrote, so the page and the JSON cannot
disagree.

    python benchmarks/results.py --from DIR [--out docs/RESULTS.md]
    python benchmarks/results.py --from docs/results    # the page as committed

``DIR`` holds the ``--json`` files of ``benchmarks/*.py`` runs (and ``egoloc ablate``'s
``ablations.json``), each named after its benchmark: ``vq3d_seed23.json``,
``training_seed0.json``, ``poses_scaling_seed0.json``, ``ablations_default.json`` (the longest
benchmark name the file name starts with; a JSON ``benchmark`` key wins). The page has one
section per benchmark: what it measures, the command that wrote each file (its seed from the
JSON), which seeds settings were tuned on and which only report, and one table per file (for
benchmarks whose JSON has one entry per configuration or per ablation row) or one row per file.
The date of a figure is the one its file name ends with (``vq3d_seed23_2026-12-25.json``:
git keeps no modification times), else its file's modification date (UTC).
``docs/results/`` keeps the JSON files the committed page was made from. A file of an unknown
benchmark still gets a table of its top-level numbers. The page is written atomically.
"""

from __future__ import annotations

import argparse
import datetime
import json
import re
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from egoloc.errors import EgolocError, InputError
from egoloc.utils.io import atomic_write

REPO = Path(__file__).resolve().parents[1]

Rows = Callable[[dict[str, Any]], dict[str, dict[str, Any]]]
"""The rows of one file's table: label -> the figures of that row."""


@dataclass(frozen=True)
class Benchmark:
    """How one benchmark's JSON becomes tables.

    Attributes:
        about: what it measures, one sentence.
        command: the command that writes a file (``{seed}``, ``{json}`` and the file's
            top-level values by name filled in).
        columns: ``(header, key)``: a dotted path into a row's figures (``moved.mean_l2``);
            ``{row}`` in it is the row's label, and a path starting with ``/`` is read from
            the whole file instead of the row.
        rows: a file's rows (``None``: the file is one row, labelled by its seed).
        seeds: what each seed is for (tuning, report, check); the others are unnamed.
    """

    about: str
    command: str
    columns: tuple[tuple[str, str], ...]
    rows: Rows | None = None
    seeds: dict[int, str] = field(default_factory=dict)


def _configurations(data: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The top-level entries that are a configuration's metrics (they hold ``succ``)."""
    return {k: v for k, v in data.items() if isinstance(v, dict) and "succ" in v}


def _ablation_rows(data: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Every ablation table's rows, labelled ``table: variant``."""
    return {
        f"{table}: {row['variant']}": row
        for table, rows in data.items()
        if isinstance(rows, list)
        for row in rows
        if isinstance(row, dict) and "variant" in row
    }


VQ3D_COLUMNS = (
    ("Succ %", "succ"), ("Succ* %", "succ_star"), ("L2 m", "l2"), ("median L2 m", "median_l2"),
    ("> 1 m", "over_1m"), ("Angle rad", "angle"), ("QwP %", "qwp"),
    ("moved: L2 m", "moved.mean_l2"), ("unmoved: L2 m", "unmoved.mean_l2"),
)  # fmt: skip

VQ3D_SEEDS = {7: "tuning", 9: "tuning", 10: "check", 11: "check", 23: "report", 24: "report",
              25: "report"}  # fmt: skip
"""The seeds of ``benchmarks/vq3d.py``: the decision's settings were tuned on 7 and 9 (10 and
11 made the same way as a check) and only reported on 23 to 25."""

BENCHMARKS: dict[str, Benchmark] = {
    "vq3d": Benchmark(
        "VQ3D end to end on a synthetic world: the default, the paper's configuration, the 2D "
        "oracle (`true_2d`) and one row per part or setting of the clip-level decision.",
        "python benchmarks/vq3d.py --seed {seed} --json {json}",
        (*VQ3D_COLUMNS, ("decision s/clip", "/decision_s_per_clip.{row}")),
        _configurations,
        VQ3D_SEEDS,
    ),
    "ablations": Benchmark(
        "`egoloc ablate`: the paper's ablation tables and the decision's, part by part, on a "
        "dataset with ground truth (here a synthetic world).",
        "egoloc ablate --data DATA --out OUT  (OUT/ablations.json, its name here saying DATA)",
        VQ3D_COLUMNS,
        _ablation_rows,
    ),
    "vq2d": Benchmark(
        "VQ2D's official metrics (AP as fractions, success and recovery in %): the pipeline's "
        "response tracks on a synthetic world per configuration, and EgoLoc's released peaks "
        "on the real Ego4D validation queries (`egoloc_peaks`).",
        "python benchmarks/vq2d.py --seed {seed} --json {json}",
        (
            ("queries", "queries"),
            ("tAP", "tAP"),
            ("tAP25", "tAP25"),
            ("stAP", "stAP"),
            ("stAP25", "stAP25"),
            ("success %", "success"),
            ("recovery %", "recovery"),
            ("s", "/wall_s.{row}"),
        ),
        lambda data: dict(data.get("metrics", {})),
    ),
    "training": Benchmark(
        "The shipped model on held-out synthetic scenes (recall, top-1, AP; goals 0.90 and "
        "0.70) and the head's training throughput. The model was trained on the worlds of "
        "seeds 1000-1002 and validated on 2000-2001, which the benchmark refuses.",
        "python benchmarks/training.py --seed {seed} --json {json}",
        (
            ("proposal recall", "proposal_recall"),
            ("top-1", "top1_accuracy"),
            ("AP", "ap"),
            ("K", "num_proposals"),
            ("recall at K = 1000", "at_paper_k.proposal_recall"),
            ("top-1 at K = 1000", "at_paper_k.top1_accuracy"),
            ("machine", "machine"),
        ),
        seeds={0: "report"},
    ),
    "retrieval": Benchmark(
        "VQ2D retrieval: the precision of the selected response frames per selection, and "
        "the cost of scoring a clip against the bare detector (the floor).",
        "python benchmarks/retrieval.py --seed {seed} --json {json}",
        (
            ("precision: default", "selected_precision.default"),
            ("fused boxes", "selected_precision.fused_boxes"),
            ("last peak", "selected_precision.last_peak"),
            ("floor s/frame", "floor_s_per_frame"),
            ("1 query s/frame", "one_query_s_per_frame"),
            ("1 query / floor", "one_query_over_floor"),
            ("4 queries / 1", "four_queries_over_one"),
            ("device", "device"),
        ),
    ),
    "poses": Benchmark(
        "The pose stage against the true poses (hard clips by default).",
        "python benchmarks/poses.py --seed {seed} --json {json}",
        (
            ("posed", "posed_fraction"),
            ("by the mapper", "posed_fraction_mapper"),
            ("median centre error / room", "median_center_error_rel"),
            ("p90", "p90_center_error_rel"),
            ("median rotation deg", "median_rotation_error_deg"),
            ("s/frame", "s_per_frame.total"),
        ),
    ),
    "poses_scaling": Benchmark(
        "The pose stage's time by clip length, against EgoLoc's COLMAP commands (`--peer`).",
        "python benchmarks/poses_scaling.py --seed {seed} --json {json}",
        (
            ("time exponent", "time_exponent"),
            ("speedup vs peer", "speedup_vs_peer"),
            ("at least", "speedup_vs_peer_at_least"),
        ),
    ),
    "real_renderings": Benchmark(
        "Poses of EgoLoc's real Matterport scan renderings (one folder per scan, `geo.txt` the "
        "cameras' centres): ours beside EgoLoc's own COLMAP 3.8 commands (`peer`), centre "
        "errors after the Sim3 over the posed unflagged images, a wrong pose is over 5 cm.",
        "python benchmarks/real_renderings.py --renderings DIR --json {json} --max-image-size "
        "1000 --peer",
        (
            ("images", "images"),
            ("posed", "posed"),
            ("flagged", "flagged"),
            ("median mm", "median_error_mm"),
            ("p90 mm", "p90_error_mm"),
            ("max mm", "max_error_mm"),
            ("wrong unflagged", "wrong_unflagged"),
            ("wall s", "seconds"),
            ("CPU s", "cpu_seconds"),
        ),
        lambda data: {
            f"{scan} {side}": {
                **figures,
                **{
                    key.replace("_m", "_mm"): None
                    if figures.get(key) is None
                    else 1000 * figures[key]
                    for key in ("median_error_m", "p90_error_m", "max_error_m")
                },
            }
            for scan, sides in data.get("scans", {}).items()
            for side, figures in sides.items()
        },  # fmt: skip
    ),
    "render": Benchmark(
        "The synthetic world: rendering speed and how well pycolmap recovers a clip.",
        "python benchmarks/render.py --seed {seed} --frames {frames} --difficulty {difficulty} "
        "--json {json}",
        (
            ("frames", "frames"),
            ("render fps", "render_fps"),
            ("per CPU s", "render_cpu_fps"),
            ("generate fps", "generate_fps"),
            ("SfM s", "sfm_s"),
            ("registered", "registered_fraction"),
            ("median centre error / room", "median_center_error_rel"),
            ("load average", "load_average"),
        ),
    ),
    "faults": Benchmark(
        "Bad input, damaged caches and killed runs: clear errors, detections, identical resumes.",
        "python benchmarks/faults.py --seed {seed} --json {json}",
        (
            ("mutations", "mutations"),
            ("clear error", "mutations_clear_error"),
            ("skipped", "mutations_skipped"),
            ("cache damages", "cache_damages"),
            ("detected", "cache_damages_detected"),
            ("kills", "kills"),
            ("resumed identical", "kills_resumed_identical"),
            ("tracebacks", "tracebacks"),
        ),
    ),
}
"""Every benchmark the page knows, by the name its files start with."""


def benchmark_of(path: Path, data: Any) -> str:
    """The benchmark a file belongs to: its ``benchmark`` key, else the longest known name its
    file name starts with, else the file name up to its first ``_``."""
    if isinstance(data, dict) and isinstance(data.get("benchmark"), str):
        return data["benchmark"]
    known = [n for n in BENCHMARKS if path.stem == n or path.stem.startswith(n + "_")]
    return max(known, key=len) if known else path.stem.split("_")[0]


def _get(data: Any, path: str) -> Any:
    for part in path.split("."):
        if not isinstance(data, dict) or part not in data:
            return None
        data = data[part]
    return data


def _cell(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        if value != 0 and abs(value) < 0.01:
            return f"{value:.2g}"
        return f"{value:.3f}" if abs(value) < 10 else f"{value:.1f}"
    if isinstance(value, dict | list):
        return "-"
    return str(value).replace("|", "/")


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    return [
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
        *("| " + " | ".join(r) + " |" for r in rows),
    ]


def _scalars(data: dict[str, Any]) -> tuple[tuple[str, str], ...]:
    """The columns of an unknown benchmark: its top-level numbers and flags."""
    return tuple(
        (k, k) for k, v in data.items() if isinstance(v, int | float) and not isinstance(v, bool)
    )


def _seed(data: Any) -> int | None:
    seed = data.get("seed") if isinstance(data, dict) else None
    return seed if isinstance(seed, int) else None


def _date(path: Path) -> str:
    named = re.search(r"(\d{4}-\d{2}-\d{2})$", path.stem)
    if named:
        return named[1]
    mtime = path.stat().st_mtime
    return datetime.datetime.fromtimestamp(mtime, datetime.timezone.utc).date().isoformat()


def _machine(data: dict[str, Any]) -> str:
    """Where a file's figures were measured, as far as the file says."""
    machine = data.get("machine")
    if isinstance(machine, dict):
        machine = ", ".join(f"{k} {v}" for k, v in machine.items())
    if machine:
        return str(machine)
    if data.get("cpu_cores"):
        return f"{data['cpu_cores']} CPU cores"
    return str(data["device"]) if data.get("device") else "machine not recorded"


class _Fields(dict[str, Any]):
    """A command's fields: the file's top-level values, ``seed`` and ``json``; a field the
    file lacks stays a placeholder."""

    def __init__(self, data: dict[str, Any], **extra: Any) -> None:
        super().__init__({**data, **extra})

    def __missing__(self, key: str) -> str:
        return "{" + key + "}"


def _file_line(path: Path, data: dict[str, Any], spec: Benchmark | None) -> str:
    seed = _seed(data)
    role = spec.seeds.get(seed, "") if spec is not None and seed is not None else ""
    fields = _Fields(data, seed="S" if seed is None else seed, json=path.name)
    command = spec.command.format_map(fields) if spec is not None else "-"
    where = f"seed {seed}" + (f" ({role})" if role else "") if seed is not None else "no seed"
    return f"`{path.name}`, {where}, written {_date(path)}, {_machine(data)}: `{command}`"


def section(name: str, files: Sequence[tuple[Path, dict[str, Any]]]) -> list[str]:
    """One benchmark's section of the page: what it measures, its seeds, its tables."""
    spec = BENCHMARKS.get(name)
    lines = [f"## {name}", ""]
    if spec is not None:
        lines += [spec.about, ""]
        if spec.seeds:
            named = ", ".join(f"{s} {role}" for s, role in sorted(spec.seeds.items()))
            lines += [f"Seeds: {named}; any other seed is neither tuned on nor chosen.", ""]
    else:
        lines += ["(not a benchmark this script knows: its top-level numbers)", ""]
    if spec is None or spec.rows is None:
        columns = spec.columns if spec is not None else _scalars(files[0][1])
        lines += [f"- {_file_line(p, d, spec)}" for p, d in files] + [""]
        rows = [
            [str(_seed(d) if _seed(d) is not None else p.stem)]
            + [_cell(_get(d, key)) for _, key in columns]
            for p, d in files
        ]
        return lines + _table(["seed", *(h for h, _ in columns)], rows) + [""]
    for path, data in files:
        lines += [f"### {_file_line(path, data, spec)}", ""]
        rows = []
        for label, figures in spec.rows(data).items():
            if "skipped" in figures:
                blank = [""] * (len(spec.columns) - 1)
                rows.append([label, f"skipped: {figures['skipped']}", *blank])
                continue
            keys = [key.replace("{row}", label) for _, key in spec.columns]
            cells = [_get(data, k[1:]) if k.startswith("/") else _get(figures, k) for k in keys]
            rows.append([label, *map(_cell, cells)])
        lines += _table(["configuration", *(h for h, _ in spec.columns)], rows) + [""]
    return lines


def render(folder: Path) -> str:
    """The page for every ``*.json`` file of ``folder``.

    Raises:
        InputError: the folder holds no JSON file, or a file is not a JSON object.
    """
    paths = sorted(folder.glob("*.json"))
    if not paths:
        raise InputError(folder, None, "a folder of the benchmarks' --json files (*.json)")
    grouped: dict[str, list[tuple[Path, dict[str, Any]]]] = {}
    for path in paths:
        try:
            data = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise InputError(path, None, "a JSON object written by a benchmark", str(e)) from e
        if not isinstance(data, dict):
            got = type(data).__name__
            raise InputError(path, None, "a JSON object written by a benchmark", got)
        grouped.setdefault(benchmark_of(path, data), []).append((path, data))
    order = [n for n in BENCHMARKS if n in grouped] + sorted(set(grouped) - set(BENCHMARKS))
    shown = folder.resolve()
    source = shown.relative_to(REPO) if shown.is_relative_to(REPO) else Path(folder.name)
    lines = [
        "# Results",
        "",
        "Every figure the benchmarks measured, from their JSON files. This page is generated: "
        f"`python benchmarks/results.py --from {source}` rewrites it; do not edit it by "
        "hand. Each table names the file, the seed and what it is for, the file's date, the "
        "machine as far as the file records it, and the command that wrote it. Figures "
        "measured before their JSON was kept, and the levers tried and not shipped, are in "
        "`docs/research-log.md` with their dates and commands.",
        "",
        "Contents: " + ", ".join(f"[{n}](#{n})" for n in order) + ".",
        "",
    ]
    for name in order:
        lines += section(name, grouped[name])
    return "\n".join(lines).rstrip() + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="docs/RESULTS.md from the benchmarks' JSON files")
    p.add_argument("--from", dest="folder", type=Path, required=True, help="the JSON files")
    p.add_argument("--out", type=Path, default=REPO / "docs" / "RESULTS.md")
    args = p.parse_args(argv)
    try:
        page = render(args.folder)
        with atomic_write(args.out) as f:
            f.write(page)
    except EgolocError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {args.out} from {len(list(args.folder.glob('*.json')))} files")
    return 0


if __name__ == "__main__":
    sys.exit(main())
