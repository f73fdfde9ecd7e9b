"""Zarr v3 stores of the data contracts: atomic writes and readers that refuse partial stores.

A store is written into a temporary sibling (``.<name>.tmp-<pid>``) and renamed into
place only once complete, with the root attribute ``complete`` set last. zarr reads a
missing chunk as the fill value without complaint, so a reader must check ``complete``
and ``format_version`` before trusting anything in a store.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import zarr

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
UNITS = (
    "scene units of the paper's supplementary table (FleX); gravity 9.81 units/s^2; 25 cm per unit for its robot table"
)


class StoreError(RuntimeError):
    """A store that is missing, incomplete or not of the expected contract."""


def temp_sibling(final: Path) -> Path:
    return final.with_name(f".{final.name}.tmp-{os.getpid()}")


def remove_stale_temps(final: Path) -> list[Path]:
    """Remove temporary siblings left by interrupted writes (any process)."""
    removed = []
    if final.parent.is_dir():
        for p in final.parent.glob(f".{final.name}.tmp-*"):
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
    return removed


@contextlib.contextmanager
def atomic_store(final: str | Path, scene: str, attrs: dict[str, Any] | None = None) -> Iterator[zarr.Group]:
    """Yield a zarr group to fill; on success it is marked complete and renamed to
    ``final`` (replacing an old store), on any exception (KeyboardInterrupt included)
    the temporary store is removed and nothing appears at ``final``."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    for p in remove_stale_temps(final):
        log.info("removed a stale temporary store %s", p)
    tmp = temp_sibling(final)
    root = zarr.open_group(str(tmp), mode="w", zarr_format=3)
    root.attrs.update(
        {"format_version": FORMAT_VERSION, "scene": scene, "units": UNITS, **(attrs or {}), "complete": False}
    )
    try:
        yield root
        root.attrs["complete"] = True
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def open_store(path: str | Path, scene: str | None = None) -> zarr.Group:
    """Open a contract store read-only; refuse one that is missing or incomplete."""
    path = Path(path)
    if not path.exists():
        raise StoreError(f"{path}: no such store")
    try:
        root = zarr.open_group(str(path), mode="r", zarr_format=3)
    except Exception as e:  # zarr raises several kinds for a non-store folder
        raise StoreError(f"{path}: not a zarr v3 group ({e})") from None
    attrs = root.attrs.asdict()
    if attrs.get("complete") is not True:
        raise StoreError(f"{path}: incomplete store (root attribute complete is not true); rerun its stage")
    if attrs.get("format_version") != FORMAT_VERSION:
        raise StoreError(f"{path}: format_version {attrs.get('format_version')!r}, expected {FORMAT_VERSION}")
    if scene is not None and attrs.get("scene") != scene:
        raise StoreError(f"{path}: holds scene {attrs.get('scene')!r}, expected {scene!r}")
    return root


def write_array(
    group: zarr.Group,
    name: str,
    data: np.ndarray,
    chunks: tuple[int, ...] | None = None,
    shards: tuple[int, ...] | None = None,
) -> None:
    """Write ``data`` as array ``name`` (zstd-compressed, the zarr v3 default); with
    ``shards``, chunks are packed into one file per shard."""
    arr = group.create_array(
        name, shape=data.shape, dtype=data.dtype, chunks=chunks or data.shape or (1,), shards=shards, overwrite=False
    )
    arr[...] = data


def store_digest(path: str | Path) -> str:
    """SHA-256 of a complete store's content: every group's attributes (the root's but
    ``complete``) and every array's path, dtype, shape and decoded values. Independent of
    compression and chunk files, so it names the data a model was trained on."""
    root = open_store(path)
    h = hashlib.sha256()

    def walk(group: zarr.Group, prefix: str) -> None:
        attrs = {k: v for k, v in group.attrs.asdict().items() if not (prefix == "" and k == "complete")}
        h.update(f"{prefix}|{json.dumps(attrs, sort_keys=True)}".encode())
        for name in sorted(group.array_keys()):
            arr = group[name]
            h.update(f"{prefix}{name}|{arr.dtype}|{arr.shape}".encode())
            if arr.ndim == 0:
                h.update(np.asarray(arr[...]).tobytes())
                continue
            row_bytes = max(1, arr.nbytes // max(1, arr.shape[0]))
            rows = max(1, (1 << 24) // row_bytes)  # 16 MiB slices: bounded memory
            for i in range(0, arr.shape[0], rows):
                h.update(np.ascontiguousarray(arr[i : i + rows]).tobytes())
        for name in sorted(group.group_keys()):
            walk(group[name], f"{prefix}{name}/")

    walk(root, "")
    return h.hexdigest()
