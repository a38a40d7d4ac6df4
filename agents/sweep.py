"""A grid of training runs and their evaluations on Ray: ``mcff agent sweep``.

A sweep is a YAML file (the format: docs/agents.md, "Sweeps"; an example:
``examples/sweep.yaml``) naming variants, training seeds and the evaluation.
Every (variant, seed) pair is one run: :func:`agents.train.train` followed by
:func:`agents.evaluate.evaluate` of its final policy, in one folder::

    DIR/<variant>/seed<S>/        the run's training folder (agents/train.py's layout)
    DIR/<variant>/seed<S>/eval.json   its evaluation report, with a "sweep" entry
    DIR/sweep.csv, DIR/sweep.md   every finished run's figures, one row per run and preset

Each run is one Ray task with one CPU (``n_envs`` CPUs with ``vec_env: subproc``)
and one torch thread, so a local sweep keeps every core busy with whole runs
rather than splitting one run's small networks over threads.

Everything but :func:`run_on_ray` is plain Python, testable without Ray:
:func:`load_sweep` reads and checks the file, :func:`plan_runs` builds and
validates every run's ``TrainConfig`` and ``EvalConfig`` before any run starts,
:func:`run_status` says what a run still needs, :func:`execute_run` does it,
and :func:`gather` / :func:`markdown_table` / :func:`write_tables` collect the
reports. Resuming: a run whose ``eval.json`` is complete (:func:`eval_complete`)
is skipped; a run whose training stopped part-way continues from its latest SB3
checkpoint (``TrainConfig.resume``); a trained run without a complete report is
only evaluated again.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agents.evaluate import METRICS, EvalConfig, write_json
from agents.train import FINAL_MODEL, MANIFEST, TrainConfig
from detector.errors import ConfigError, DataError

EVAL_REPORT = "eval.json"
"""A run's evaluation report, in its folder."""
TABLE_CSV = "sweep.csv"
TABLE_MD = "sweep.md"

INSTALL_HINT = "pip install -c constraints.txt -e '.[ray]'"
"""How to install the sweep's optional dependencies (ray, pyyaml), from the repository root."""

TOP_KEYS = ("out", "seeds", "train", "eval", "variants")
"""The keys of a sweep file."""
SWEEP_SET_FIELDS = ("out_dir", "seed", "resume", "torch_threads")
"""TrainConfig fields the sweep sets for every run; a sweep file must not."""
TRAIN_DEFAULTS: dict[str, Any] = {"n_envs": 1, "vec_env": "dummy", "progress_bar": False}
"""The sweep's defaults where they differ from TrainConfig's: one env in the task's process
(the task holds one CPU), no progress bar (many runs share one terminal)."""

_VARIANT_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
"""A variant names a folder: no separators, no leading dot."""


@dataclass(frozen=True)
class SweepSpec:
    """A sweep file, read and checked for its structure (field values are checked by
    :func:`plan_runs`)."""

    seeds: tuple[int, ...]
    """Training seeds, each run once per variant."""
    variants: dict[str, dict[str, Any]]
    """Variant name -> its TrainConfig fields (over ``train``), with an optional ``eval``
    mapping of EvalConfig fields (over ``eval``)."""
    train: dict[str, Any] = field(default_factory=dict)
    """TrainConfig fields shared by every variant."""
    eval: dict[str, Any] = field(default_factory=dict)
    """EvalConfig fields shared by every variant."""
    out: Path | None = None
    """The sweep's folder, if the file names one (``--out`` overrides it)."""
    source: str = "<sweep>"
    """The file it was read from, for messages."""


@dataclass(frozen=True)
class RunSpec:
    """One (variant, seed) run: its validated configurations and its folder."""

    variant: str
    seed: int
    train: TrainConfig
    """With ``out_dir`` the run's folder and ``resume=False`` (``execute_run`` resumes)."""
    eval: EvalConfig

    @property
    def run_dir(self) -> Path:
        return self.train.out_dir

    @property
    def report_path(self) -> Path:
        return self.run_dir / EVAL_REPORT

    @property
    def name(self) -> str:
        return f"{self.variant}/seed{self.seed}"

    @property
    def num_cpus(self) -> int:
        """CPUs the run's task reserves: its env processes with ``subproc``, else one."""
        return self.train.n_envs if self.train.vec_env == "subproc" else 1


# --- reading and planning ------------------------------------------------------


def _field_names(cls: type) -> set[str]:
    return {f.name for f in dataclasses.fields(cls)}


def _mapping(value: Any, where: str) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ConfigError(f"{where} must be a mapping of fields, got {value!r}")
    for key in value:
        if not isinstance(key, str):
            raise ConfigError(f"{where}: field names must be strings, got {key!r}")
    return dict(value)


def _check_fields(values: Mapping[str, Any], allowed: set[str], where: str, cls: str) -> None:
    unknown = sorted(set(values) - allowed)
    if unknown:
        raise ConfigError(f"{where}: unknown {cls} field(s) {unknown}; allowed: {sorted(allowed)}")


def parse_sweep(data: Any, source: str = "<sweep>") -> SweepSpec:
    """Check a sweep file's parsed content (``yaml.safe_load``) for its structure.

    Raises ConfigError naming ``source`` and the offending key: unknown top-level keys,
    unknown TrainConfig / EvalConfig fields, fields the sweep sets itself
    (``SWEEP_SET_FIELDS``), seeds that are not distinct integers >= 0, variant names
    that are not plain folder names.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"{source}: a sweep file is a mapping with keys {TOP_KEYS}")
    unknown = sorted(set(data) - set(TOP_KEYS))
    if unknown:
        raise ConfigError(f"{source}: unknown key(s) {unknown}; allowed: {list(TOP_KEYS)}")
    train_fields = _field_names(TrainConfig) - set(SWEEP_SET_FIELDS)
    eval_fields = _field_names(EvalConfig)

    seeds = data.get("seeds")
    if not isinstance(seeds, list) or not seeds:
        raise ConfigError(f"{source}: seeds must be a non-empty list of integers >= 0")
    for seed in seeds:
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ConfigError(f"{source}: seeds must be integers >= 0, got {seed!r}")
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"{source}: seeds must be distinct, got {seeds}")

    def train_block(values: Mapping[str, Any], where: str, extra: set[str]) -> None:
        set_here = sorted(set(values) & set(SWEEP_SET_FIELDS))
        if set_here:
            raise ConfigError(
                f"{where}: {set_here} are set by the sweep (seed from seeds, out_dir as "
                "DIR/<variant>/seed<S>, resume with --resume, torch_threads 1)"
            )
        _check_fields(values, train_fields | extra, where, "TrainConfig")

    train = _mapping(data.get("train"), f"{source}: train")
    train_block(train, f"{source}: train", set())
    evaluation = _mapping(data.get("eval"), f"{source}: eval")
    _check_fields(evaluation, eval_fields, f"{source}: eval", "EvalConfig")

    raw_variants = data.get("variants")
    if not isinstance(raw_variants, Mapping) or not raw_variants:
        raise ConfigError(f"{source}: variants must be a non-empty mapping of name -> fields")
    variants: dict[str, dict[str, Any]] = {}
    for name, values in raw_variants.items():
        if not isinstance(name, str) or not _VARIANT_NAME.match(name):
            raise ConfigError(
                f"{source}: variant name {name!r} must be letters, digits, '.', '_' or '-' "
                "(it names a folder)"
            )
        where = f"{source}: variants.{name}"
        fields_ = _mapping(values, where)
        train_block(fields_, where, {"eval"})
        if "eval" in fields_:
            fields_["eval"] = _mapping(fields_["eval"], f"{where}.eval")
            _check_fields(fields_["eval"], eval_fields, f"{where}.eval", "EvalConfig")
        variants[name] = fields_

    out = data.get("out")
    if out is not None and (not isinstance(out, str) or not out):
        raise ConfigError(f"{source}: out must be a folder path, got {out!r}")
    return SweepSpec(
        seeds=tuple(seeds),
        variants=variants,
        train=train,
        eval=evaluation,
        out=None if out is None else Path(out),
        source=source,
    )


def load_yaml(path: Path) -> Any:
    """The parsed YAML of ``path``; DataError naming it when it is missing or malformed.

    ImportError (with :data:`INSTALL_HINT`) when pyyaml is not installed.
    """
    try:
        import yaml
    except ImportError as exc:
        raise ImportError(f"the sweep needs pyyaml; install it with: {INSTALL_HINT}") from exc
    if not path.is_file():
        raise DataError(f"sweep file {path} does not exist")
    try:
        return yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        message = " ".join(str(exc).split())
        raise DataError(f"sweep file {path} is not valid YAML: {message}") from None


def load_sweep(path: Path) -> SweepSpec:
    """Read and check a sweep file (:func:`load_yaml`, :func:`parse_sweep`)."""
    return parse_sweep(load_yaml(path), str(path))


def _coerce(cls: type, values: dict[str, Any]) -> dict[str, Any]:
    """YAML spellings -> the dataclass's types: ints and plain strings like ``5e-4`` (which
    YAML 1.1 reads as a string) for float fields, lists for tuple fields."""
    hints = {f.name: str(f.type) for f in dataclasses.fields(cls)}
    out = dict(values)
    for name, value in values.items():
        hint = hints.get(name, "")
        if hint == "float" and not isinstance(value, bool):
            if isinstance(value, int):
                out[name] = float(value)
            elif isinstance(value, str):
                try:
                    out[name] = float(value)
                except ValueError:
                    pass  # the dataclass names the bad value
        elif hint.startswith("tuple") and isinstance(value, list):
            out[name] = tuple(value)
    return out


def _check_detector(config: TrainConfig, where: str) -> None:
    """A run that needs the detector finds its checkpoint before any run starts."""
    if config.perception == "oracle":
        return
    from detector.io.checkpoint import resolve_checkpoint

    spec = config.env_kwargs.get("detector_checkpoint", "default")
    path = resolve_checkpoint(str(spec))
    if not path.is_file():
        raise DataError(
            f"{where}: detector checkpoint {path} does not exist (perception "
            f"{config.perception!r} needs it; see `mcff detector train`, or use oracle)"
        )


def plan_runs(spec: SweepSpec, out_dir: Path) -> list[RunSpec]:
    """Every (variant, seed) run of ``spec`` in ``out_dir``, each configuration validated.

    A run's TrainConfig is ``TRAIN_DEFAULTS``, then ``spec.train``, then the variant's
    fields, with ``seed`` and ``out_dir = out_dir/<variant>/seed<S>``. Its EvalConfig is
    ``spec.eval`` then the variant's ``eval``, where ``perception`` defaults to the
    training perception, ``presets`` to the training weather and ``env_kwargs`` to the
    training ``env_kwargs`` (given, it replaces them: a run can train on an oversampled
    mix and be evaluated on the uniform one); a SAC run is evaluated with continuous
    actions. Raises ConfigError naming the run and the field, or DataError for a missing
    detector checkpoint, before anything is run.
    """
    runs = []
    for variant, fields_ in spec.variants.items():
        train_fields = {k: v for k, v in fields_.items() if k != "eval"}
        eval_fields = {**spec.eval, **fields_.get("eval", {})}
        for seed in spec.seeds:
            where = f"{spec.source}: variants.{variant}, seed {seed}"
            merged = {**TRAIN_DEFAULTS, **spec.train, **train_fields}
            for name, value in (
                ("env_kwargs", merged.get("env_kwargs", {})),
                ("eval.env_kwargs", eval_fields.get("env_kwargs", {})),
            ):
                if not isinstance(value, dict):
                    raise ConfigError(f"{where}: {name} must be a mapping, got {value!r}")
            try:
                train = TrainConfig(
                    **_coerce(TrainConfig, merged),
                    seed=seed,
                    out_dir=out_dir / variant / f"seed{seed}",
                )
            except (TypeError, ValueError) as exc:
                raise ConfigError(f"{where}: TrainConfig: {exc}") from None
            env_kwargs = dict(eval_fields.get("env_kwargs", train.env_kwargs))
            if train.algo == "sac":
                env_kwargs.setdefault("action_type", "continuous")
            evaluation = {
                "perception": train.perception,
                "presets": (train.weather,),
                **eval_fields,
                "env_kwargs": env_kwargs,
            }
            try:
                config = EvalConfig(**_coerce(EvalConfig, evaluation))
            except (TypeError, ValueError) as exc:
                raise ConfigError(f"{where}: EvalConfig: {exc}") from None
            _check_detector(train, where)
            runs.append(RunSpec(variant, seed, train, config))
    return runs


# --- run state -----------------------------------------------------------------


def _json(value: Any) -> Any:
    """``value`` as it reads back from JSON (tuples -> lists, Paths -> strings)."""
    return json.loads(json.dumps(value, default=str))


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def trained_steps(run: RunSpec) -> int | None:
    """Steps of the run's finished training, or None while it is not finished (at its
    current budget)."""
    manifest = _read_json(run.run_dir / MANIFEST)
    if not isinstance(manifest, dict) or not manifest.get("done"):
        return None
    steps = manifest.get("num_timesteps")
    if not isinstance(steps, int) or steps < run.train.timesteps:
        return None
    return steps if (run.run_dir / FINAL_MODEL).is_file() else None


def sweep_entry(run: RunSpec, num_timesteps: int) -> dict[str, Any]:
    """What ``eval.json`` records of the run under ``"sweep"``, JSON-ready."""
    return {
        "variant": run.variant,
        "seed": run.seed,
        "num_timesteps": num_timesteps,
        "eval_config": _json(dataclasses.asdict(run.eval)),
    }


def eval_complete(run: RunSpec) -> bool:
    """Whether ``run.report_path`` is the run's finished evaluation at its current settings:
    it parses, it is this variant and seed, it was made with this EvalConfig after at
    least ``timesteps`` training steps, and every preset holds all its episodes and
    metrics. (``write_json`` replaces the file in one step, so an interrupted evaluation
    leaves none.)"""
    report = _read_json(run.report_path)
    if not isinstance(report, dict) or not isinstance(report.get("sweep"), dict):
        return False
    entry = report["sweep"]
    if (entry.get("variant"), entry.get("seed")) != (run.variant, run.seed):
        return False
    if entry.get("eval_config") != _json(dataclasses.asdict(run.eval)):
        return False
    steps = entry.get("num_timesteps")
    if not isinstance(steps, int) or steps < run.train.timesteps:
        return False
    presets = report.get("presets")
    if not isinstance(presets, dict) or set(presets) != set(run.eval.presets):
        return False
    for entry in presets.values():
        if not isinstance(entry, dict) or len(entry.get("episodes", [])) != run.eval.episodes:
            return False
        if not set(METRICS) <= set(entry.get("metrics", {})):
            return False
    return True


def run_status(run: RunSpec) -> str:
    """``"done"`` (complete report: skipped), ``"evaluate"`` (trained, report missing or
    stale), ``"resume"`` (training stopped part-way, or its budget was raised: it
    continues from its latest checkpoint) or ``"new"`` (nothing saved)."""
    if eval_complete(run):
        return "done"
    if trained_steps(run) is not None:
        return "evaluate"
    if (run.run_dir / MANIFEST).is_file():
        return "resume"
    return "new"


def check_out_dir(runs: Sequence[RunSpec], resume: bool) -> None:
    """Refuse, before any run starts, to write over earlier runs without ``resume``, or to
    resume a run that was trained with other settings (agents.train's manifest check)."""
    from agents.train import _check_manifest

    for run in runs:
        if run.run_dir.exists() and not run.run_dir.is_dir():
            raise ConfigError(f"run folder {run.run_dir} is a file")
        if not resume:
            if run.run_dir.is_dir() and any(run.run_dir.iterdir()):
                raise ConfigError(
                    f"{run.run_dir} already holds a run; pass --resume to continue the sweep "
                    "(finished runs are skipped) or choose another --out"
                )
            continue
        try:
            _check_manifest(dataclasses.replace(run.train, resume=True))
        except ValueError as exc:
            raise ConfigError(f"{run.name}: {exc}; remove the folder to rerun it") from None


# --- one run -------------------------------------------------------------------


@dataclass(frozen=True)
class RunOutcome:
    """What one executed run did."""

    variant: str
    seed: int
    status: str
    """The run's :func:`run_status` before it ran."""
    num_timesteps: int
    report_path: Path
    resumed_from: Path | None = None


def execute_run(run: RunSpec) -> RunOutcome:
    """Train (or resume, or skip a finished training) and evaluate one run; write
    ``eval.json``. One torch thread (``TrainConfig.torch_threads`` and here for the
    evaluation): the run holds one CPU of the sweep.

    An entry point of a Ray worker (or of any process): it sets torch's thread count.
    """
    import torch

    from agents.evaluate import evaluate, load_policy
    from agents.train import train

    torch.set_num_threads(1)
    status = run_status(run)
    resumed_from = None
    if status == "done":
        report = _read_json(run.report_path)
        return RunOutcome(run.variant, run.seed, status, report["sweep"]["num_timesteps"],
                          run.report_path)  # fmt: skip
    steps = trained_steps(run)
    if steps is None:
        # resume=True also starts a run that saved nothing yet (agents.train's manifest check).
        result = train(dataclasses.replace(run.train, resume=True))
        steps, resumed_from = result.num_timesteps, result.resumed_from
    loaded = load_policy(str(run.run_dir / FINAL_MODEL), run.train.algo)
    report = evaluate(loaded.policy, run.eval, label=run.variant)
    report["sweep"] = sweep_entry(run, steps)
    write_json(report, run.report_path)
    return RunOutcome(run.variant, run.seed, status, steps, run.report_path, resumed_from)


# --- the table -----------------------------------------------------------------

CSV_COLUMNS = (
    "variant",
    "seed",
    "preset",
    "episodes",
    "num_timesteps",
    "collision_rate",
    "collision_low",
    "collision_high",
    "mean_speed_mps",
    "mean_speed_low",
    "mean_speed_high",
    "return",
    "return_low",
    "return_high",
)


def gather(runs: Sequence[RunSpec]) -> tuple[list[dict[str, Any]], list[RunSpec]]:
    """``(rows, missing)``: one row per preset of every run with a complete report (in plan
    order; keys ``CSV_COLUMNS``, missing bounds None), and the runs without one."""
    rows: list[dict[str, Any]] = []
    missing: list[RunSpec] = []
    for run in runs:
        if not eval_complete(run):
            missing.append(run)
            continue
        report = _read_json(run.report_path)
        for preset in run.eval.presets:
            entry = report["presets"][preset]
            m = entry["metrics"]
            rows.append(
                {
                    "variant": run.variant,
                    "seed": run.seed,
                    "preset": preset,
                    "episodes": len(entry["episodes"]),
                    "num_timesteps": report["sweep"]["num_timesteps"],
                    "collision_rate": m["collision_rate"]["value"],
                    "collision_low": m["collision_rate"]["low"],
                    "collision_high": m["collision_rate"]["high"],
                    "mean_speed_mps": m["mean_speed_mps"]["value"],
                    "mean_speed_low": m["mean_speed_mps"]["low"],
                    "mean_speed_high": m["mean_speed_mps"]["high"],
                    "return": m["return"]["value"],
                    "return_low": m["return"]["low"],
                    "return_high": m["return"]["high"],
                }
            )
    return rows, missing


def _cell(value: float, low: float | None, high: float | None, digits: int) -> str:
    if low is None or high is None or not (math.isfinite(low) and math.isfinite(high)):
        return f"{value:.{digits}f}"
    return f"{value:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def markdown_table(rows: Sequence[Mapping[str, Any]], confidence: float = 0.95) -> str:
    """The rows as a markdown table, intervals in brackets (none with one episode)."""
    header = ["variant", "seed", "preset", "episodes", "steps", "crash rate",
              "mean speed (m/s)", "return"]  # fmt: skip
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in rows:
        cells = [
            str(row["variant"]),
            str(row["seed"]),
            str(row["preset"]),
            str(row["episodes"]),
            str(row["num_timesteps"]),
            _cell(row["collision_rate"], row["collision_low"], row["collision_high"], 3),
            _cell(row["mean_speed_mps"], row["mean_speed_low"], row["mean_speed_high"], 2),
            _cell(row["return"], row["return_low"], row["return_high"], 2),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    level = f"{100 * confidence:g}%"
    note = (
        f"Brackets: {level} confidence intervals over the evaluation episodes (crash rate: "
        "Wilson score; mean speed and return: Student t; none with one episode)."
    )
    return "\n".join(lines) + f"\n\n{note}\n"


def csv_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """The rows as CSV with ``CSV_COLUMNS`` (an interval bound that is undefined is empty)."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=CSV_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: "" if row[k] is None else row[k] for k in CSV_COLUMNS})
    return buffer.getvalue()


def write_tables(runs: Sequence[RunSpec], out_dir: Path) -> tuple[Path, Path, list[RunSpec]]:
    """Gather the finished runs into ``out_dir/sweep.csv`` and ``out_dir/sweep.md``;
    returns both paths and the runs still missing a report."""
    rows, missing = gather(runs)
    confidence = runs[0].eval.confidence if runs else 0.95
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path, md_path = out_dir / TABLE_CSV, out_dir / TABLE_MD
    csv_path.write_text(csv_table(rows))
    md_path.write_text(markdown_table(rows, confidence))
    return csv_path, md_path, missing


# --- the Ray layer ---------------------------------------------------------------


def import_ray() -> Any:
    """``ray``, or ImportError with :data:`INSTALL_HINT`."""
    try:
        import ray
    except ImportError as exc:
        raise ImportError(f"the sweep needs ray; install it with: {INSTALL_HINT}") from exc
    return ray


def run_on_ray(
    runs: Sequence[RunSpec],
    address: str | None = None,
    num_cpus: int | None = None,
    on_done: Callable[[RunSpec, RunOutcome | None, str | None], None] | None = None,
) -> dict[str, RunOutcome | str]:
    """Run every run of ``runs`` as a Ray task (:func:`execute_run`); returns run name ->
    its outcome, or the error message of a run that failed (the others go on).

    ``address`` None starts a local Ray on ``num_cpus`` cores (None: all of them);
    otherwise it joins that cluster (``ray start --head`` prints the address), whose
    nodes must have the project installed and the sweep folder at the same path.
    An already initialised Ray session is used as it is and left running.
    ``on_done(run, outcome, error)`` is called as each run ends.
    """
    ray = import_ray()
    started = not ray.is_initialized()
    if started:
        if address is None:
            ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
    try:
        task = ray.remote(execute_run)
        pending = {
            task.options(num_cpus=run.num_cpus, max_retries=0).remote(run): run for run in runs
        }
        results: dict[str, RunOutcome | str] = {}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                run = pending.pop(ref)
                try:
                    outcome: RunOutcome = ray.get(ref)
                except Exception as exc:  # a failed run must not stop the others
                    message = " ".join(str(getattr(exc, "cause", None) or exc).split())
                    results[run.name] = message
                    if on_done is not None:
                        on_done(run, None, message)
                    continue
                results[run.name] = outcome
                if on_done is not None:
                    on_done(run, outcome, None)
        return results
    finally:
        if started:
            ray.shutdown()
