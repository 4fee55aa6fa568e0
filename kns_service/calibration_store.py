"""The calibration file: the calibration learnt in flight (:mod:`kns_service.nav.calibration`)
kept across restarts, so that a daemon killed in flight warm-starts from it.

Format (JSON, one object): ``format`` ("kns-calibration"), ``version`` (1), ``identity``
(a hash of what makes the calibration belong to this vehicle and configuration: the
configured ``vehicle_id``, the filter's state blocks, the IMU rate, the inputs' names,
protocols and kinds), ``saved_unix_s``, ``t_fusion_s``, ``mode``, ``calibration``
(``{block: {"value": [...], "sigma": [...]}}``) and ``sha256``, the checksum of the
canonical JSON of all the other fields.

Written atomically: a temporary file in the same directory, fsync, rename over the old
one, fsync of the directory -- a crash at any instant leaves the old file or the new one,
never a torn one. Read with every check: a file that does not parse, has another format
or version, a wrong checksum or another identity is rejected with a log line naming why,
and the daemon starts cold.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path

log = logging.getLogger(__name__)

FORMAT = "kns-calibration"
VERSION = 1


def identity(cfg) -> str:
    """Hash (hex) of what ties a calibration to this vehicle and configuration."""
    key = {"vehicle_id": cfg.calibration.vehicle_id,
           "blocks": list(cfg.fusion.filter.blocks()),
           "imu_rate_hz": cfg.fusion.imu_rate_hz,
           "inputs": [[i.name, i.protocol, list(i.fused_kinds)] for i in cfg.inputs]}
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()


def _checksum(doc: dict) -> str:
    body = {k: v for k, v in doc.items() if k != "sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, allow_nan=False).encode()).hexdigest()


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a crash leaves either the old or the new file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    dfd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


class CalibrationStore:
    """The calibration file of one configuration (``[calibration]``)."""

    def __init__(self, cfg, wall_clock) -> None:
        self.path = Path(cfg.calibration.path)
        self.identity = identity(cfg)
        self._wall = wall_clock
        self.saves = 0
        self.save_errors = 0
        self.loaded: dict | None = None
        self.rejected: str | None = None

    def load(self) -> dict | None:
        """The stored calibration, or None (no file, or rejected: logged, ``rejected`` says
        why) -- then the daemon starts cold."""
        p = self.path
        if not p.exists():
            log.info("calibration: no file %s; cold start", p)
            return None
        try:
            doc = json.loads(p.read_bytes())
            reason = None
            if not isinstance(doc, dict) or doc.get("format") != FORMAT:
                reason = "not a KNS calibration file"
            elif doc.get("version") != VERSION:
                reason = f"version {doc.get('version')!r}, expected {VERSION}"
            elif doc.get("sha256") != _checksum(doc):
                reason = "checksum mismatch (corrupted)"
            elif doc.get("identity") != self.identity:
                reason = "belongs to another vehicle or configuration (identity differs)"
            elif not isinstance(doc.get("calibration"), dict):
                reason = "no calibration table"
        except (OSError, ValueError) as exc:
            reason = f"unreadable ({type(exc).__name__}: {exc})"
        if reason is not None:
            self.rejected = reason
            log.warning("calibration: %s rejected: %s; cold start", p, reason)
            return None
        self.loaded = doc
        log.info("calibration: warm start from %s (saved at fusion time %.1f s in mode %s): %s",
                 p, doc.get("t_fusion_s", float("nan")), doc.get("mode"),
                 ", ".join(f"{b} {_fmt(e)}" for b, e in doc["calibration"].items()))
        return doc["calibration"]

    def save(self, calibration: dict, t_fusion_s: float, mode: str) -> bool:
        """Write ``calibration`` atomically; False (logged, counted) on an I/O error."""
        doc = {"format": FORMAT, "version": VERSION, "identity": self.identity,
               "saved_unix_s": self._wall(), "t_fusion_s": float(t_fusion_s), "mode": mode,
               "calibration": calibration}
        doc["sha256"] = _checksum(doc)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            write_atomic(self.path, json.dumps(doc, indent=1, allow_nan=False).encode())
        except (OSError, ValueError) as exc:
            self.save_errors += 1
            log.warning("calibration: cannot save %s: %s", self.path, exc)
            return False
        self.saves += 1
        return True


def _fmt(entry: dict) -> str:
    return "[" + " ".join(f"{v:.4g}±{s:.2g}" for v, s in zip(entry["value"], entry["sigma"])) + "]"
