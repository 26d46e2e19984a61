"""Configuration files and the training run behind ``train.py``.

A configuration is a YAML mapping with the sections ``data`` (:class:`PairDataModule` arguments),
``model`` (:class:`FMapModule` arguments) and ``trainer`` (Lightning ``Trainer`` arguments, plus
``progress_bar_refresh``), and the top-level keys ``name``, ``seed``, ``out``, ``threads`` (torch
intra-op threads, ``null`` for torch's default), ``validate_before`` (validate the untrained
network first, for a step-0 error) and ``init`` (start from the weights of a shipped model, e.g.
``pretrained``, or a checkpoint: fine-tuning; ignored when resuming). ``trainer.strategy`` is a Lightning strategy name
(``auto``, ``ddp``, ``ddp_spawn``, …) or a mapping ``{name: ddp, process_group_backend: gloo, …}``
passed to that strategy's class.
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import time
import warnings
from pathlib import Path
from typing import Any, Mapping, Sequence

import yaml

__all__ = ["load_config", "apply_overrides", "build", "fit", "main", "DEFAULT_CONFIG"]

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "default.yaml"  # shipped in the package

_TRAINER_DEFAULTS: dict[str, Any] = {
    "max_steps": 1000,
    "val_check_interval": 200,
    "log_every_n_steps": 10,
    "accelerator": "cpu",
    "devices": 1,
    "strategy": "auto",
    "num_nodes": 1,
    "deterministic": True,
    "precision": "32-true",
    "progress_bar_refresh": 10,
}


def load_config(path: str | os.PathLike) -> dict[str, Any]:
    """The YAML configuration at ``path`` as a dict (sections ``data``, ``model``, ``trainer``)."""
    with open(path) as fh:
        cfg = yaml.safe_load(fh) or {}
    if not isinstance(cfg, dict):
        raise ValueError(f"{path}: a configuration must be a YAML mapping")
    for section in ("data", "model", "trainer"):
        cfg.setdefault(section, {})
        if not isinstance(cfg[section], dict):
            raise ValueError(f"{path}: section {section!r} must be a mapping")
    cfg.setdefault("name", Path(path).stem)
    cfg.setdefault("seed", 0)
    return cfg


def apply_overrides(cfg: dict[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    """``key.sub=value`` overrides (values parsed as YAML: ``3``, ``1e-3``, ``true``, ``[1, 2]``, ``null``)."""
    cfg = copy.deepcopy(cfg)
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"--set expects key=value, got {item!r}")
        key, raw = item.split("=", 1)
        value = yaml.safe_load(raw) if raw.strip() else ""
        if isinstance(value, str):
            try:  # YAML 1.1 reads 1e-3 (no dot) as a string: accept it as a number
                value = float(value)
            except ValueError:
                pass
        node = cfg
        parts = key.strip().split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ValueError(f"--set {key}: {p!r} is not a section")
        node[parts[-1]] = value
    return cfg


def _strategy(spec: Any):
    if not isinstance(spec, Mapping):
        return spec
    from lightning.pytorch.strategies import StrategyRegistry

    spec = dict(spec)
    name = spec.pop("name", "ddp")
    if name not in StrategyRegistry:
        raise ValueError(f"unknown strategy {name!r} (known: {sorted(StrategyRegistry)})")
    entry = StrategyRegistry[name]
    return entry["strategy"](**{**entry["init_params"], **spec})


def build(cfg: Mapping[str, Any], out: str | os.PathLike):
    """``(datamodule, module, trainer, report)`` for a configuration, writing under ``out``."""
    import lightning as L
    from lightning.pytorch.callbacks import LearningRateMonitor, ModelCheckpoint, TQDMProgressBar
    from lightning.pytorch.loggers import CSVLogger

    from .callbacks import StopAtStep, TrainingReport
    from .datamodule import PairDataModule
    from .module import FMapModule

    out = Path(out)
    data_cfg = dict(cfg["data"])
    data_cfg.setdefault("seed", cfg.get("seed", 0))
    ds = data_cfg.get("dataset", "synthetic")
    if ds != "synthetic" and not Path(ds).is_absolute() and not Path(ds).exists() and (REPO_ROOT / ds).exists():
        data_cfg["dataset"] = str(REPO_ROOT / ds)  # relative to the repository root rather than the working directory
    dm = PairDataModule(**data_cfg)
    model_cfg = dict(cfg["model"])
    model_cfg.setdefault("input", dm.input)
    model_cfg.setdefault("n_wks", dm.n_wks)
    model_cfg.setdefault("k_eig", dm.k_eig)
    model_cfg.setdefault("up_axis", str(dm.augment.get("up_axis", "z")))
    model_cfg.setdefault("shapes", dm.shapes_as or "mesh")
    model_cfg.setdefault("cloud_neighbors", dm.cloud_neighbors)
    model_cfg.setdefault("cloud_contacts", dm.cloud_contacts)
    model_cfg.setdefault("k_elastic", dm.k_elastic)
    if int(model_cfg["k_elastic"]) > dm.k_elastic:
        raise ValueError(f"model.k_elastic={model_cfg['k_elastic']} needs as many elastic functions per shape; "
                         f"data.k_elastic is {dm.k_elastic}")
    module = FMapModule(**model_cfg)

    tcfg = {**_TRAINER_DEFAULTS, **cfg["trainer"]}
    refresh = int(tcfg.pop("progress_bar_refresh", 10))
    tcfg["strategy"] = _strategy(tcfg.get("strategy", "auto"))
    if tcfg.get("val_check_interval") is not None:
        tcfg.setdefault("check_val_every_n_epoch", None)  # validate every val_check_interval steps
    report = TrainingReport(out / "val_history.jsonl")
    ckpt = ModelCheckpoint(
        dirpath=out, filename="best-step{step}-err{val/geo_err:.2f}", monitor="val/geo_err", mode="min",
        save_top_k=1, save_last=True, auto_insert_metric_name=False,
    )
    callbacks = [ckpt, report, LearningRateMonitor(logging_interval="step")]
    if cfg.get("stop_at_step"):
        callbacks.append(StopAtStep(int(cfg["stop_at_step"])))
    if refresh > 0:
        callbacks.append(TQDMProgressBar(refresh_rate=refresh))
    trainer = L.Trainer(
        default_root_dir=out,
        logger=CSVLogger(save_dir=out, name="logs"),
        callbacks=callbacks,
        enable_progress_bar=refresh > 0,
        num_sanity_val_steps=tcfg.pop("num_sanity_val_steps", 0),
        **tcfg,
    )
    return dm, module, trainer, report


def _resolve_resume(resume: str | None, out: Path) -> str | None:
    if resume is None:
        return None
    if resume == "auto":
        last = out / "last.ckpt"
        return str(last) if last.exists() else None
    if not Path(resume).exists():
        raise FileNotFoundError(f"{resume}: no such checkpoint")
    return resume


def fit(cfg: Mapping[str, Any], out: str | os.PathLike | None = None, resume: str | None = None, quiet: bool = False) -> dict[str, Any]:
    """Train with ``cfg``; returns a summary (``val_geo_err``, ``best_geo_err``, ``last_ckpt``,
    ``best_ckpt``, ``global_step``, ``start_step``, ``history``, ``seconds``, ``trainer``, ``module``)."""
    import lightning as L
    import torch

    t_start = time.perf_counter()
    warnings.filterwarnings("ignore", message=".*Sparse CSR tensor support is in beta.*")
    warnings.filterwarnings("ignore", message=".*does not have many workers.*")
    warnings.filterwarnings("ignore", message=".*Using `DistributedSampler` with the dataloaders.*")
    warnings.filterwarnings("ignore", message=".*(sparse|CSR).*beta.*")
    warnings.filterwarnings("ignore", message=".*isinstance.treespec, LeafSpec.*")  # Lightning-internal deprecation
    warnings.filterwarnings("ignore", message=r".*Checkpoint directory .* exists and is not empty.*")
    out = Path(out if out is not None else cfg.get("out") or Path("runs") / cfg.get("name", "run"))
    if cfg.get("threads"):
        torch.set_num_threads(int(cfg["threads"]))
    L.seed_everything(int(cfg.get("seed", 0)), workers=True, verbose=False)
    dm, module, trainer, report = build(cfg, out)
    ckpt_path = _resolve_resume(resume, out)
    if trainer.is_global_zero:
        out.mkdir(parents=True, exist_ok=True)
        with open(out / "config.yaml", "w") as fh:
            yaml.safe_dump(json.loads(json.dumps(cfg, default=str)), fh, sort_keys=False)
    say = (lambda *a: None) if quiet else (lambda *a: print(*a, flush=True) if trainer.is_global_zero else None)
    if ckpt_path:
        say(f"resuming from {ckpt_path}")
    elif resume == "auto":
        say(f"no checkpoint in {out}: starting from scratch")
    if cfg.get("init") and not ckpt_path:
        # Fine-tuning: the weights of a shipped model or checkpoint, the optimiser and schedule fresh.
        from ..learned import load_model

        module.load_state_dict(load_model(cfg["init"]).state_dict())
        say(f"weights from {cfg['init']}")
    initial = None
    if cfg.get("validate_before") and not ckpt_path:
        res = trainer.validate(module, datamodule=dm, verbose=False)
        initial = float(res[0]["val/geo_err"]) if res and "val/geo_err" in res[0] else None
        if initial is not None:
            say(f"[step 0] val/geo_err {initial:.2f} (untrained)")
    trainer.fit(module, datamodule=dm, ckpt_path=ckpt_path)
    last = out / "last.ckpt"
    trainer.save_checkpoint(last, weights_only=False)  # the final state (resumable), whatever the validation schedule
    step = int(trainer.global_step)
    if report.last_val is not None and report.last_val[0] == step:
        final = report.last_val[1]
    else:
        res = trainer.validate(module, datamodule=dm, verbose=False)
        final = float(res[0].get("val/geo_err", float("nan"))) if res else float("nan")
    ckpt_cb = trainer.checkpoint_callback
    best_path = getattr(ckpt_cb, "best_model_path", "") or None
    best = getattr(ckpt_cb, "best_model_score", None)
    best = float(best) if best is not None else None
    best = final if best is None else min(best, final)
    seconds = time.perf_counter() - t_start
    summary = {
        "val_geo_err": final, "best_geo_err": best, "initial_geo_err": initial, "last_ckpt": str(last),
        "best_ckpt": best_path, "global_step": step, "start_step": report.start_step,
        "history": report.history, "seconds": seconds, "skipped_steps": module.n_skipped,
        "log_dir": trainer.logger.log_dir if trainer.logger is not None else None,
    }
    if trainer.is_global_zero:
        with open(out / "result.json", "w") as fh:
            json.dump(summary, fh, indent=1)
    say(f"final val/geo_err (x100, {len(dm.val_pairs)} pairs): {final:.2f}  (best {best:.2f})")
    say(f"checkpoint: {last}" + (f"  best: {best_path}" if best_path else ""))
    say(f"trained {step - (report.start_step or 0)} steps in {seconds / 60:.1f} min (total wall time)")
    summary.update(trainer=trainer, module=module, datamodule=dm)
    return summary


def build_parser(default_config: str | os.PathLike | None = None) -> argparse.ArgumentParser:
    default_config = Path(default_config or DEFAULT_CONFIG)
    p = argparse.ArgumentParser(
        prog="train.py",
        description="Unsupervised deep functional maps (DiffusionNet + regularised fmaps + ULRSSM losses).",
        epilog="Without arguments, trains on the embedded synthetic family (configs/default.yaml).",
    )
    p.add_argument("--config", default=str(default_config), help=f"YAML configuration (default {default_config})")
    p.add_argument("--max-steps", type=int, default=None, help="override trainer.max_steps")
    p.add_argument("--resume", default=None, metavar="CKPT|auto", help="resume from a checkpoint; 'auto': OUT/last.ckpt if present")
    p.add_argument("--out", default=None, help="output folder (default: the config's 'out', else runs/NAME)")
    p.add_argument("--seed", type=int, default=None, help="override the seed")
    p.add_argument("--set", nargs="+", action="extend", default=[], metavar="KEY=VALUE",
                   help="override config entries, e.g. model.k=30 trainer.devices=2 (repeatable)")
    return p


def main(argv: Sequence[str] | None = None, default_config: str | os.PathLike | None = None) -> int:
    """``train.py``'s command line; ``default_config`` is used without ``--config``."""
    args = build_parser(default_config).parse_args(argv)
    cfg = load_config(args.config)
    cfg = apply_overrides(cfg, args.set)
    if args.max_steps is not None:
        cfg["trainer"]["max_steps"] = args.max_steps
    if args.seed is not None:
        cfg["seed"] = args.seed
    fit(cfg, out=args.out, resume=args.resume)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
