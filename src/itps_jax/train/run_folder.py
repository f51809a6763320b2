"""The output folder of a run: its layout, the guard against starting over a run, the cleanup
of killed writes, and the training log.

Layout::

    out/log.jsonl                    one JSON record per log block (step, loss, lr, time_s)
    out/checkpoint/checkpoint.json   step, configs, dataset hash, tensor names, sha256
    out/checkpoint/state-XXXXXXXX.safetensors  params, EMA, optimiser state, RNG key data
    out/pretrained_model/            LeRobot layout (config.json + model.safetensors, float16)
    out/loss.png, out/command.txt
"""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

from itps_jax.train.checkpoint import CKPT_META, TEMP_SUFFIX, read_index, write_atomic

__all__ = [
    "CKPT_DIR",
    "LOG_NAME",
    "EXPORT_DIR",
    "RunExistsError",
    "prepare_out",
    "remove_temp_files",
    "read_log",
    "truncate_log",
    "plot_losses",
]

CKPT_DIR = "checkpoint"
LOG_NAME = "log.jsonl"
EXPORT_DIR = "pretrained_model"
PLOT_NAME = "loss.png"


class RunExistsError(FileExistsError):
    """The output folder already holds a run, and neither resume nor overwrite was asked for."""


def _run_files(out: Path) -> list[Path]:
    """The files of an earlier run present in ``out``."""
    candidates = (out / CKPT_DIR / CKPT_META, out / LOG_NAME, out / EXPORT_DIR / "model.safetensors")
    return [p for p in candidates if p.is_file()]


def prepare_out(out, resume: bool, overwrite: bool) -> None:
    """Readies ``out`` for a run: refuses to start over an earlier run unless told to, removes
    the earlier run when ``overwrite``, and deletes temp files that killed writes left.

    Raises:
      RunExistsError: ``out`` holds a checkpoint, a log or an export, and neither ``resume``
        nor ``overwrite`` is set.
    """
    out = Path(out)
    found = _run_files(out)
    if found and not (resume or overwrite):
        raise RunExistsError(
            f"{out} already holds a training run ({', '.join(str(p.relative_to(out)) for p in found)}). "
            "Pass --resume to continue it, --overwrite to start over and delete it, or choose another --out.")
    if overwrite:
        shutil.rmtree(out / CKPT_DIR, ignore_errors=True)
        shutil.rmtree(out / EXPORT_DIR, ignore_errors=True)
        for name in (LOG_NAME, PLOT_NAME):
            (out / name).unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    remove_temp_files(out)


def remove_temp_files(out) -> list[Path]:
    """Deletes what killed writes left in a run folder; returns the paths removed.

    That is the temp files of :func:`itps_jax.train.write_atomic` (``.<name>.<random>.tmp``) in
    ``out`` and its checkpoint and export folders, and tensor files of the checkpoint folder
    that its ``checkpoint.json`` does not name (a kill between writing the tensors and the
    index). Only one process may train in a folder at a time, so none of these is in use.
    """
    out = Path(out)
    removed = []
    for folder in (out, out / CKPT_DIR, out / EXPORT_DIR):
        if folder.is_dir():
            removed += [p for p in folder.glob(f".*{TEMP_SUFFIX}") if p.is_file()]
    ckpt = out / CKPT_DIR
    if (ckpt / CKPT_META).is_file():
        try:
            named = read_index(ckpt)["weights"]
        except (ValueError, KeyError):
            named = None  # an unreadable index is reported when it is read; delete nothing it may need
        if named is not None:
            removed += [p for p in ckpt.glob("state-*.safetensors") if p.name != named]
    for p in removed:
        p.unlink(missing_ok=True)
    if removed:
        warnings.warn(f"Removed {len(removed)} file(s) left by interrupted writes in {out}: "
                      f"{', '.join(p.name for p in removed)}.")
    return removed


def read_log(path) -> list[dict]:
    """The records of ``log.jsonl``; a torn last line (a kill mid-write) is dropped with a warning.

    Raises:
      ValueError: a line other than the last is not JSON (the log is damaged, not torn).
    """
    path = Path(path)
    if not path.is_file():
        return []
    lines = [ln for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    records = []
    for i, line in enumerate(lines):
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError as e:
            if i < len(lines) - 1:
                raise ValueError(f"{path}, line {i + 1}, is not JSON ({e}); the log is damaged.") from None
            warnings.warn(f"{path}: dropped a torn last line ({line[:60]!r}).")
    return records


def truncate_log(path, step: int) -> float:
    """Keeps the records up to ``step`` (those after it were written after the checkpoint a
    resume starts from) and drops a torn last line.

    Returns the training wall time recorded at ``step`` (0 if none), so time keeps adding up.
    """
    records = [r for r in read_log(path) if r["step"] <= step]
    write_atomic(Path(path), "".join(json.dumps(r) + "\n" for r in records).encode())
    return float(records[-1]["time_s"]) if records else 0.0


def plot_losses(log_path, png_path) -> None:
    """Loss curve (log scale) from ``log.jsonl`` to a PNG, with matplotlib's Agg canvas."""
    import io

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    records = read_log(log_path)
    fig = Figure(figsize=(6, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    if records:
        ax.plot([r["step"] for r in records], [r["loss"] for r in records], lw=1)
        if all(r["loss"] > 0 for r in records):
            ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("training loss")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    write_atomic(Path(png_path), buf.getvalue())
