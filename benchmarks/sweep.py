"""The steering sweep, written once over the scene contract: every policy x method on a scene's
trials, scored by the scene's metrics, beside the paper's numbers, with a β sweep.

Each role's policy (``scene.policies``) x method (the benchmark table's ``methods``) samples a
batch of 32 per trial of one of the scene's tasks (``--task``, default its first) with 10 DDIM
steps, GD and SS at the task's β (``task.guide_ratio``); a method name may be one of the table's
variants (:class:`Variant`: a base method with its own β or β schedule), which runs its base
method's compiled program. All trials of a method run in one compiled program
(:class:`benchmarks.runner.Program`), split into ``--chunk`` trials per call. Fractions of
trials (``task.proportion_metrics``) get 95% Wilson intervals and
the benchmark's ``paired_findings`` paired differences on the same trials.
Each scene has a benchmark module (``python -m benchmarks.maze2d``, ``python -m
benchmarks.block_stacking``) holding its :class:`Table`: what it reproduces of the paper.

Which run is the default depends on the device JAX sees: on a CPU the quick run (the table's
``quick`` settings, e.g. 20 trials and a three-point β sweep on 5 of them: minutes on 2 cores),
elsewhere the full one (every trial, the whole β grid). ``--full`` / ``--quick`` choose
explicitly; the choice is printed.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import math
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Sequence

import numpy as np
from tqdm import tqdm

import itps_jax
from itps_jax.policies.unet import IMPLS
from itps_jax.schedules import SCHEDULERS
from itps_jax.steering import METHOD_TABLE, default_guide_ratio
from benchmarks import plots
from benchmarks.runner import (CI_COMPILER_OPTIONS, Program, default_chunk, device_info, load_policies,
                               skips_role, tiny_policies, write_text)
from benchmarks.stats import paired_difference, wilson_interval
from itps_jax.scenes import load_scene, task_of

__all__ = [
    "BETA_GRID", "QUICK", "Table", "Variant", "table_of", "proportion_intervals", "collision_by_group", "outcomes_by_group",
    "group_table", "paired_findings", "paired_table", "markdown_table", "run_mode", "run_size", "build_parser", "main",
]

#: The full β sweep (plus the scene's default β); ``--quick`` runs ``table.quick["beta_grid"]``.
BETA_GRID = (0.0, 5.0, 10.0, 20.0, 40.0, 60.0, 100.0, 150.0)
#: ``--quick``: 20 trials, a three-point β sweep (0, the scene's default, 150) on 5 of them.
QUICK = {"trials": 20, "sweep_trials": 5, "beta_grid": (0.0, 150.0)}


@dataclasses.dataclass(frozen=True)
class Variant:
    """A named steering setting a benchmark runs beside its plain methods: a base method and
    its guide ratio β, optionally switched off for the last share of the visited denoising steps.

    The paper's β_{i≤I} = 0 (§IV-B) with N = 100, I = 50 keeps β on for i = N..51 (the high-noise
    first half) and off for i = 50..1; ``late_off_share = 0.5`` says the same for any N: the last
    ``floor(0.5 · S)`` of the S visited steps have β = 0 (with 10 DDIM steps, the last 5).

    Attributes:
      method: the steering method it runs (one that reads β: ``"gd"``, ``"ss"``, ...).
      guide_ratio: β while guidance is on.
      late_off_share: share in [0, 1) of the visited steps, counted from the last, with β = 0.

    Example:
        >>> Variant("gd", 100.0, late_off_share=0.5).guide_ratios(4).tolist()
        [100.0, 100.0, 0.0, 0.0]
    """

    method: str
    guide_ratio: float
    late_off_share: float = 0.0

    def __post_init__(self):
        guided = [m for m, row in METHOD_TABLE.items() if row.guide]
        if self.method not in guided:
            raise ValueError(f"a variant steers with a method that reads β ({guided}), got {self.method!r}")
        if not math.isfinite(self.guide_ratio) or self.guide_ratio < 0:
            raise ValueError(f"guide_ratio must be finite and >= 0, got {self.guide_ratio!r}")
        if not 0.0 <= self.late_off_share < 1.0:
            raise ValueError(f"late_off_share must lie in [0, 1), got {self.late_off_share!r}")

    def n_off(self, n_visit: int) -> int:
        """How many of ``n_visit`` visited steps, counted from the last, run with β = 0."""
        return math.floor(self.late_off_share * n_visit)

    def guide_ratios(self, n_visit: int) -> np.ndarray:
        """The per-visited-step β ``(n_visit,)`` float32, in the order the sampler visits them
        (highest noise first), as ``itps_jax.steer``'s ``guide_ratio`` takes it."""
        if n_visit < 1:
            raise ValueError(f"need at least one visited step, got {n_visit}")
        g = np.full(n_visit, self.guide_ratio, np.float32)
        g[n_visit - self.n_off(n_visit):] = 0.0
        return g

    def describe(self, n_visit: int) -> str:
        """One phrase for a table caption, e.g. ``"GD β=100 for the first 5 of 10 steps then 0"``."""
        off = self.n_off(n_visit)
        head = f"{self.method.upper()} β={self.guide_ratio:g}"
        return f"{head} for the first {n_visit - off} of {n_visit} steps then 0" if off else head


@dataclasses.dataclass(frozen=True)
class Table:
    """What a scene's benchmark reproduces of the paper, kept out of the scene (as MuJoCo
    Playground keeps training settings out of an environment).

    Attributes:
      methods: ``{role: method names}`` the benchmark runs for each policy role: names of
        ``itps_jax.METHOD_TABLE`` (the paper's six, ``gd_clip``, ...) or of ``variants``; the table's columns.
      paper: the paper's reported numbers, ``{role: {method: {metric: value}}}``.
      metric_rows: ``((key, label), ...)`` the results table shows, in order.
      units: one phrase for the table caption.
      paired_findings: ``((method, baseline, metric), ...)``: the paper's findings compared on
        the same trials; ``metric`` is ``"collision"`` or a key of the task's ``proportion_metrics``.
      variants: ``{name: Variant}``, the named settings beside the plain methods; may be empty.
      quick: ``{"trials": int, "sweep_trials": int, "beta_grid": (β, ...)}``, what ``--quick`` runs.
      sampler: ``(scheduler, steps)`` the DP samples with unless ``--scheduler`` / ``--steps`` say
        otherwise: ``("DDIM", 10)`` (the published maze code) or ``("DDPM", 100)`` (block stacking's).

    Raises:
      ValueError: for a method name that is neither a steering method nor one of ``variants``,
        or a variant that shadows a steering method.
    """

    methods: Mapping[str, Sequence[str]]
    paper: Mapping[str, Mapping[str, Mapping[str, float]]]
    metric_rows: Sequence[tuple[str, str]]
    units: str
    paired_findings: Sequence[tuple[str, str, str]] = ()
    variants: Mapping[str, Variant] = dataclasses.field(default_factory=dict)
    quick: Mapping[str, Any] = dataclasses.field(default_factory=lambda: dict(QUICK))
    sampler: tuple[str, int] = ("DDIM", 10)

    def __post_init__(self):
        if self.sampler[0] not in SCHEDULERS or int(self.sampler[1]) < 1:
            raise ValueError(f"sampler must be ('DDIM' or 'DDPM', steps >= 1), got {self.sampler!r}")
        unknown = sorted({m for ms in self.methods.values() for m in ms} - set(METHOD_TABLE) - set(self.variants))
        clash = sorted(set(self.variants) & set(METHOD_TABLE))
        if unknown:
            raise ValueError(f"method names {unknown} are neither steering methods nor variants")
        if clash:
            raise ValueError(f"variants {clash} shadow steering methods")

    def base_method(self, name: str) -> str:
        """The steering method that method name ``name`` runs (a variant's base method)."""
        variant = self.variants.get(name)
        return name if variant is None else variant.method

    def resolve(self, name: str, n_visit: int, guide_ratio: Mapping[str, float]) -> tuple[str, object]:
        """``(base method, β)`` that method name ``name`` runs with ``n_visit`` visited steps.

        A variant gives its base method and its per-visited-step β (``(n_visit,)``); a plain
        method runs at the task's β (``guide_ratio``, 0 for the methods that do not read it).
        """
        if name in self.variants:
            return self.base_method(name), self.variants[name].guide_ratios(n_visit)
        return name, default_guide_ratio(name, guide_ratio)


def table_of(scene_name: str) -> Table:
    """The :class:`Table` of scene ``scene_name``'s benchmark (``benchmarks.<scene_name>.TABLE``).

    Raises:
      ValueError: the scene has no benchmark module with a ``TABLE``.
    """
    try:
        module = importlib.import_module(f"benchmarks.{scene_name}")
    except ModuleNotFoundError:
        module = None
    table = getattr(module, "TABLE", None)
    if not isinstance(table, Table):
        raise ValueError(f"scene {scene_name!r} has no benchmark table: benchmarks/{scene_name}.py must define "
                         "TABLE = benchmarks.sweep.Table(...)")
    return table


def proportion_intervals(per_trial: dict, proportion_metrics: dict) -> dict:
    """95% Wilson intervals ``{metric: [lo, hi]}`` of each fraction-of-trials metric, from its
    per-trial yes/no array (``proportion_metrics``: metric -> per-trial key)."""
    out = {}
    for metric, key in proportion_metrics.items():
        x = np.asarray(per_trial[key], bool)
        out[metric] = [float(v) for v in wilson_interval(int(x.sum()), int(x.size))]
    return out


def collision_by_group(per: dict, groups: dict) -> dict:
    """Collision rate per role x method over each named trial group (``None`` for an empty one):
    e.g. tells a sketch that leads into walls from a policy that leaves its manifold."""
    def mean(x):
        return float(np.mean(x)) if x.size else None

    return {p: {m: {g: mean(r["collision"][mask]) for g, mask in groups.items()} for m, r in d.items()}
            for p, d in per.items()}


def group_table(by_group: dict, groups: dict) -> str:
    """Markdown for :func:`collision_by_group`."""
    fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    names = list(groups)
    lines = ["Collision by trial group: " + ", ".join(f"{g} ({int(groups[g].sum())} trials)" for g in names) + ".",
             "", "| Policy | Method | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for p, d in by_group.items():
        for m, r in d.items():
            lines.append(f"| {p.upper()} | {m.upper()} | " + " | ".join(fmt(r[g]) for g in names) + " |")
    return "\n".join(lines) + "\n"


def outcomes_by_group(per: dict, groups: dict, proportion_metrics: dict, keys=("ta", "cs", "as")) -> dict:
    """Fraction-of-trials metrics (``keys``, of ``proportion_metrics``: metric -> per-trial key) per
    role x method over each named trial group, ``None`` for an empty group: e.g. TA where the
    batch PR ranks holds the intended cube, and where it does not."""
    keys = [k for k in keys if k in proportion_metrics]
    return {p: {m: {g: ({k: float(np.mean(np.asarray(r[proportion_metrics[k]], bool)[mask])) for k in keys}
                        if mask.any() else None) for g, mask in groups.items()}
                for m, r in d.items()} for p, d in per.items()}


def outcome_group_table(by_group: dict, groups: dict) -> str:
    """Markdown for :func:`outcomes_by_group`: one column per group, cells the metrics in order
    (TA / CS / AS)."""
    names = list(groups)
    keys = next((list(v) for d in by_group.values() for r in d.values() for v in r.values() if v), [])
    lines = [f"{' / '.join(k.upper() for k in keys)} by trial group: "
             + ", ".join(f"{g} ({int(groups[g].sum())} trials)" for g in names) + ".",
             "", "| Policy | Method | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for p, d in by_group.items():
        for m, r in d.items():
            cells = ["-" if r[g] is None else " / ".join(f"{v:.2f}" for v in r[g].values()) for g in names]
            lines.append(f"| {p.upper()} | {m.upper()} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def paired_findings(per: dict, pairs, proportion_metrics: Optional[dict] = None, role: str = "dp") -> dict:
    """:func:`benchmarks.stats.paired_difference` ``{metric: {"method-baseline": result}}`` for each
    ``(method, baseline, metric)`` of ``pairs`` (a scene's ``paired_findings``) that ``role`` ran.

    Collision compares the per-trial collision rates; a fraction-of-trials metric its per-trial
    yes/no array (``proportion_metrics``: metric -> per-trial key).
    """
    keys = dict(proportion_metrics or {})
    runs, out = per.get(role, {}), {}
    for m, b, metric in pairs:
        if m in runs and b in runs:
            k = keys.get(metric, metric)
            a_, b_ = (np.asarray(runs[x][k], np.float64) for x in (m, b))
            out.setdefault(metric, {})[f"{m}-{b}"] = paired_difference(a_, b_)
    return out


def paired_table(paired: dict, labels: Optional[dict] = None) -> str:
    """Markdown for :func:`paired_findings` (percentage points), one table per metric;
    ``labels`` names the metrics (default: the key capitalised)."""
    blocks = []
    for metric, rows in paired.items():
        name = (labels or {}).get(metric, metric).rstrip(" ↓↑")
        name = name[:1].upper() + name[1:]
        lines = [f"{name} differences on the same trials (DP; percentage points, 95% paired bootstrap "
                 "over trials):", "", "| Pair | Difference | 95% interval |", "|---|---|---|"]
        for k, r in rows.items():
            lo, hi = r["ci95"]
            lines.append(f"| {k.upper().replace('-', ' − ')} | {100 * r['mean']:+.2f} | "
                         f"[{100 * lo:+.2f}, {100 * hi:+.2f}] |")
        blocks.append("\n".join(lines) + "\n")
    return "\n".join(blocks)


def markdown_table(table: Table, results: dict, caption: str = "") -> str:
    """Rows: each role x metric of ``table.metric_rows``; columns: methods (variants included);
    cells ``ours (paper)``, or ``ours [95% interval] (paper)`` where the result holds a ``ci95``."""
    methods = list(dict.fromkeys(m for ms in table.methods.values() for m in ms))
    lines = ["| Policy | Metric | " + " | ".join(m.upper() for m in methods) + " |",
             "|---|---|" + "---|" * len(methods)]
    for role in table.methods:
        if role not in results:
            continue
        for key, label in table.metric_rows:
            cells = []
            for m in methods:
                r, p = results[role].get(m), table.paper.get(role, {}).get(m)
                ours = f"{r[key]:.3f}" if r else "-"
                if r and key in r.get("ci95", {}):
                    lo, hi = r["ci95"][key]
                    ours += f" [{lo:.2f}, {hi:.2f}]"
                cells.append(f"{ours} ({p[key]:.2f})" if p and key in p else ours)
            lines.append(f"| {role.upper()} | {label} | " + " | ".join(cells) + " |")
    return (caption + "\n\n" if caption else "") + "\n".join(lines) + "\n"


def run_mode(args: argparse.Namespace, platform: str, quick_trials: int = 20) -> tuple[bool, str]:
    """``(quick, why)``: ``--quick``/``--full`` as given, else quick on a CPU and full elsewhere."""
    if args.quick and args.full:
        raise SystemExit("--quick and --full exclude each other")
    if args.quick or args.full:
        return bool(args.quick), "as asked"
    if platform == "cpu":
        return True, "the default on a CPU; --full runs every trial and the whole β grid"
    return False, f"the default on a {platform.upper()}; --quick runs {quick_trials} trials"


def _shown_path(path) -> str:
    """``path`` relative to the working directory when it lies inside it (results name the
    shipped trials the same way wherever the repository is), else as given."""
    path = Path(path)
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def run_size(args: argparse.Namespace, quick: bool, table: Table, n_available: int) -> tuple[int, int]:
    """``(trials, β-sweep trials)`` a run takes of ``n_available``: ``--n-trials`` and
    ``--sweep-trials`` as given; else a ``--trials`` file someone names runs whole, and ``--quick``
    takes the table's quick sizes of the shipped trials."""
    n = min(args.n_trials or (table.quick["trials"] if quick and args.trials is None else n_available), n_available)
    return n, min(args.sweep_trials or (table.quick["sweep_trials"] if quick else n), n)


def build_parser(scene, prog: Optional[str] = None, out: Optional[Path] = None,
                 quick: Optional[Mapping[str, Any]] = None,
                 sampler: tuple[str, int] = ("DDIM", 10)) -> argparse.ArgumentParser:
    """The sweep's options for ``scene``; ``out`` is ``--out``'s default (``results/<scene>_sweep``),
    ``quick`` the table's quick-run sizes (default :data:`QUICK`), ``sampler`` the table's
    ``(scheduler, steps)``."""
    ap = argparse.ArgumentParser(prog=prog or f"python -m benchmarks.sweep {scene.name}",
                                 description=f"{scene.name}: steering sweep, every policy x method, beside the paper.")
    mode = ap.add_argument_group("run size (default: --quick on a CPU, --full elsewhere)")
    q = QUICK if quick is None else quick
    mode.add_argument("--quick", action="store_true",
                      help=f"{q['trials']} trials; β sweep at {', '.join(f'{b:g}' for b in q['beta_grid'])} "
                           f"and the default, on {q['sweep_trials']} trials")
    mode.add_argument("--full", action="store_true", help="every trial, the whole β grid")
    ap.add_argument("--out", type=Path, default=Path(out or f"results/{scene.name}_sweep"))
    for role, name in scene.policies.items():
        ap.add_argument(f"--{role}", default=name, help="shipped name or pretrained_model folder ('none' skips)")
    ap.add_argument("--task", choices=list(scene.tasks), default=next(iter(scene.tasks)),
                    help="the scene's task whose trials run (default: %(default)s)")
    ap.add_argument("--trials", type=Path, default=None, help="trial file (default: the task's shipped trials)")
    ap.add_argument("--n-trials", type=int, default=None, help=f"first N trials (default: all; quick: {q['trials']} of the task's shipped "
                         "trials, every trial of a --trials file)")
    ap.add_argument("--sweep-trials", type=int, default=None,
                    help=f"trials in the β sweep (default: all; quick: {q['sweep_trials']})")
    ap.add_argument("--methods", default=None,
                    help="comma list of the DP's methods (default: the table's); any steering method "
                         "(e.g. gd_clip) or the table's variants")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--steps", type=int, default=int(sampler[1]), help="denoising steps the DP visits (default %(default)s)")
    ap.add_argument("--scheduler", type=str.upper, default=sampler[0], choices=SCHEDULERS,
                    help="the DP's reverse step (DDIM with eta 0, or DDPM's stochastic step; default %(default)s)")
    ap.add_argument("--chunk", type=int, default=None,
                    help="trials per compiled call (0: all at once; default: 10 on a CPU, else all)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-sweep", action="store_true", help="skip the β sweep")
    ap.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"),
                    help="the DP's U-Net arithmetic (DiffusionPolicy.compute_dtype)")
    ap.add_argument("--unet-impl", default="reference", choices=IMPLS,
                    help="the DP's U-Net implementation (DiffusionPolicy.unet_impl); on a CPU with bf16 "
                         "matrix units, --unet-impl gemm --dtype bfloat16 is the fast pair")
    ap.add_argument("--tiny", action="store_true", help=argparse.SUPPRESS)  # CI: tiny random policies
    return ap


def main(scene_name: str, argv: Optional[Sequence[str]] = None, prog: Optional[str] = None,
         out: Optional[Path] = None, add_arguments: Optional[Callable] = None,
         extra_run: Optional[Callable] = None, table: Optional[Table] = None,
         configure_task: Optional[Callable] = None) -> dict:
    """The sweep on scene ``scene_name``; returns the report it also writes to ``results.json``.

    ``prog`` names the command in ``--help`` and ``out`` is ``--out``'s default (a scene's entry
    module passes its own). A scene with one role also gets ``"methods"``, that role's results.

    ``table`` is what the run reproduces (default :func:`table_of` the scene). A scene's entry
    adds a run of its own through two hooks: ``add_arguments(parser)`` adds its
    options, and ``extra_run(args, report, policies, quick) -> (entries, markdown)`` runs after
    the sweep; its entries join the report and its markdown the table before either is written.
    ``configure_task(args, task) -> (task, settings)`` sets the task up from the scene's options
    before anything runs; its ``settings`` join the report's.
    """
    scene = load_scene(scene_name)
    table = table_of(scene_name) if table is None else table
    parser = build_parser(scene, prog, out, table.quick, table.sampler)
    if add_arguments is not None:
        add_arguments(parser)
    args = parser.parse_args(argv)
    if args.methods:
        names = tuple(dict.fromkeys(m.strip().lower() for m in args.methods.split(",") if m.strip()))
        try:
            table = dataclasses.replace(table, methods={**table.methods, "dp": names})
        except ValueError as e:
            parser.error(f"--methods: {e}")
    t_start = time.perf_counter()
    info = device_info()
    quick, why = run_mode(args, info["platform"], table.quick["trials"])
    args.out.mkdir(parents=True, exist_ok=True)
    if args.tiny:  # CI's random policies, in the roles not skipped ('none')
        policies = {r: p for r, p in tiny_policies(scene, args.seed).items() if not skips_role(getattr(args, r))}
    else:
        policies = load_policies({role: getattr(args, role) for role in scene.policies})
    if "dp" in policies:
        dp = dataclasses.replace(policies["dp"], compute_dtype=args.dtype, unet_impl=args.unet_impl)
        policies["dp"] = dp.with_scheduler(args.scheduler)
    task = task_of(scene, args.task)
    task_settings = {}
    if configure_task is not None:
        task, task_settings = configure_task(args, task)
    trials = task.load_trials(args.trials)
    n, n_sweep = run_size(args, quick, table, len(trials))
    trials = trials[:n]
    chunk = default_chunk(args.chunk, info["platform"])
    print(f"{'quick' if quick else 'full'} run: {why}.\ndevice: {info['device']} ({info['platform']}) "
          f"x {info['n_devices']} (trials sharded); {len(trials)} trials x batch {args.batch}")

    results, per, samples, timing, programs, betas = {}, {}, {}, {}, {}, {}
    for role, policy in policies.items():
        results[role], per[role], samples[role], timing[role], betas[role] = {}, {}, {}, {}, {}
        for m in table.methods[role]:
            base = table.base_method(m)
            if (role, base) not in programs:  # a variant reuses its base method's executable
                programs[role, base] = Program(task, policy, base, trials, args.batch, args.steps, args.seed, chunk,
                                               compiler_options=CI_COMPILER_OPTIONS if args.tiny else None)
            prog = programs[role, base]
            _, beta = table.resolve(m, prog.n_visit, task.guide_ratio)
            betas[role][m] = np.asarray(beta).tolist()
            t0 = time.perf_counter()
            prog.compiled(min(prog.chunk, n))
            t1 = time.perf_counter()
            out = prog(beta, desc=f"{role}/{m}")
            t2 = time.perf_counter()
            summary, per[role][m] = task.evaluate(base, out, trials, args.seed)
            summary["non_finite"] = float(1.0 - np.mean(np.isfinite(out["actions"]).all(axis=(-2, -1))))
            if task.proportion_metrics:
                summary["ci95"] = proportion_intervals(per[role][m], task.proportion_metrics)
            results[role][m] = summary
            timing[role][m] = {"compile_s": round(t1 - t0, 3), "run_s": round(t2 - t1, 3)}
            samples[role][m] = out["policy_actions"] if base == "op" else out["actions"]

    sweep, sweep_timing = {}, {}
    if "dp" in policies and not args.no_sweep:
        grid = sorted(set(table.quick["beta_grid"] if quick else BETA_GRID))
        for m in (x for x in ("gd", "ss") if x in table.methods["dp"]):
            rows, t0 = [], time.perf_counter()
            default = task.guide_ratio[m]
            for beta in tqdm(sorted(set(grid) | {default}), desc=f"dp/{m} β sweep ({n_sweep} trials)", unit="β"):
                if beta == default:  # the main run's trials already hold this point
                    sub = {k: v[:n_sweep] for k, v in per["dp"][m].items()}
                    summary = task.summarize(sub)
                else:
                    out = programs["dp", m](beta, n=n_sweep)
                    summary, _ = task.evaluate(m, out, trials[:n_sweep], args.seed)
                rows.append({"beta": beta, **{k: v for k, v in summary.items() if not isinstance(v, dict)}})
            sweep[m], sweep_timing[m] = rows, round(time.perf_counter() - t0, 3)

    run_methods = {m for ms in (table.methods[r] for r in policies) for m in ms}
    steering = [f"{m.upper()} β={b:g}" + (f" M={itps_jax.DEFAULTS['ss_mcmc_steps']}" if m == "ss" else "")
                for m, b in task.guide_ratio.items() if m in run_methods]
    steering += [f"{name.upper()} = {v.describe(programs['dp', v.method].n_visit)}"
                 for name, v in table.variants.items() if name in run_methods and ("dp", v.method) in programs]
    cells = "ours [95% Wilson interval over trials] (paper)" if task.proportion_metrics else "ours (paper)"
    caption = (f"{scene.name} steering: {cells}. {len(trials)} trials x {args.batch} samples, "
               f"{args.steps} {args.scheduler} steps, {', '.join(steering)}; "
               f"{table.units}; DP U-Net {args.unet_impl}/{args.dtype}; device {info['device']}.")
    groups = task.trial_groups(trials, per.get("dp"))
    by_group = collision_by_group(per, groups)
    outcome_groups = outcomes_by_group(per, groups, task.proportion_metrics) if task.proportion_metrics else {}
    paired = paired_findings(per, table.paired_findings, task.proportion_metrics)
    markdown = markdown_table(table, results, caption) + "\n" + group_table(by_group, groups)
    if outcome_groups:
        markdown += "\n" + outcome_group_table(outcome_groups, groups)
    if paired:
        markdown += "\n" + paired_table(paired, dict(table.metric_rows))
    plots.plot_tradeoff(results, table.paper, table.metric_rows, table.units, args.out / "tradeoff.png")
    plots.plot_qualitative(scene, task, samples, trials, per, args.out / "qualitative.png")
    if sweep:
        plots.plot_beta_sweep(sweep, table.metric_rows, table.units, args.out / "beta_sweep.png")
    wall = time.perf_counter() - t_start
    report = {
        **info,
        "scene": scene.name,
        "settings": {"task": task.name, "trials": _shown_path(args.trials or task.default_trials), "n_trials": len(trials),
                     "batch_size": args.batch, "num_inference_steps": args.steps, "scheduler": args.scheduler,
                     "beta": dict(task.guide_ratio),
                     "variants": {k: dataclasses.asdict(v) for k, v in table.variants.items()},
                     "guide_ratios": betas,
                     "ss_mcmc_steps": itps_jax.DEFAULTS["ss_mcmc_steps"], "op_steps": itps_jax.DEFAULTS["op_steps"],
                     "seed": args.seed, "chunk": min(chunk or len(trials), len(trials)), "quick": quick,
                     "tiny": args.tiny, "sweep_trials": n_sweep, "dp_compute_dtype": args.dtype,
                     "dp_unet_impl": args.unet_impl,
                     "policies": {k: (("tiny" if args.tiny else getattr(args, k)), type(p).__name__,
                                      dict(horizon=p.horizon, T=p.config.n_action_steps))
                                  for k, p in policies.items()},
                     **task_settings},
        "results": results, "paper": table.paper,
        "beta_sweep": sweep, "timing": timing, "beta_sweep_s": sweep_timing, "wall_s": round(wall, 3),
        "trial_groups": {g: int(mask.sum()) for g, mask in groups.items()},
        "collision_by_group": by_group,
        **({"outcomes_by_group": outcome_groups} if outcome_groups else {}),
        "paired": paired,
        # The collision slice again under the key earlier result files use.
        "paired_collision": paired.get("collision", {}),
        "per_trial_collision": {p: {m: [round(float(x), 6) for x in r["collision"]] for m, r in d.items()}
                                for p, d in per.items()},
    }
    if len(table.methods) == 1 and next(iter(table.methods)) in results:
        report["methods"] = results[next(iter(table.methods))]
    if extra_run is not None:
        entries, extra = extra_run(args, report, policies, quick)
        report.update(entries)
        markdown += "\n" + extra
        report["wall_s"] = round(time.perf_counter() - t_start, 3)
    write_text(args.out / "table.md", markdown)
    write_text(args.out / "results.json", json.dumps(report, indent=2) + "\n")
    print(markdown)
    print(f"wall {report['wall_s']:.1f} s; wrote {args.out}/table.md, results.json and PNGs")
    return report


if __name__ == "__main__":
    import sys

    from itps_jax.scenes import scene_names

    if len(sys.argv) < 2 or sys.argv[1] not in scene_names():
        sys.exit(f"usage: python -m benchmarks.sweep SCENE [options]; SCENE is one of {list(scene_names())} "
                 "(python -m benchmarks.sweep SCENE --help lists the options)")
    main(sys.argv[1], sys.argv[2:])
