"""Helpers shared by the stage entry points in ``stages/``."""

from __future__ import annotations

import contextlib
import json
import logging
import multiprocessing as mp
import os
import signal
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from intphys.config import ConfigError, Params, load_params
from intphys.io.stores import StoreError

log = logging.getLogger("intphys")


def setup_logging() -> None:
    logging.basicConfig(level=os.environ.get("INTPHYS_LOG", "INFO"), format="%(levelname)s %(name)s: %(message)s")


def load_or_exit(path: str | Path, *, precisions: bool = True) -> Params:
    """Load params; on a bad file log the error and exit 2 before any work.
    ``precisions``: as ``load_params``."""
    try:
        p = load_params(path, precisions=precisions)
    except ConfigError as e:
        log.error("%s", e)
        raise SystemExit(2) from None
    for r in p.resolved_here():  # a precision this machine chose: the stage's numbers depend on it
        log.info("%s (auto)", r)
    return p


def interrupt_on_sigterm() -> None:
    """Make SIGTERM (and SIGINT, which a shell ignores in background jobs and Python then
    leaves ignored) unwind like Ctrl-C, so atomic writers clean up after themselves."""

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write a text file atomically: a temp sibling, then rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_json(path: str | Path, data: Any) -> None:
    """Write JSON atomically, keys sorted, so reruns give identical bytes."""
    write_text_atomic(path, json.dumps(data, indent=2, sort_keys=True) + "\n")


def require_file_or_exit(path: str | Path) -> Path:
    """An upstream stage's file; a missing one is logged and the stage exits 2."""
    path = Path(path)
    if not path.is_file():
        log.error("%s: missing; run the stage that writes it first", path)
        raise SystemExit(2)
    return path


def read_json_or_exit(path: str | Path) -> Any:
    """An upstream stage's JSON; a missing one is logged and the stage exits 2."""
    return json.loads(require_file_or_exit(path).read_text())


def open_input_or_exit(opener: Callable[..., Any], path: str | Path, scene: str, scale: str, made_by: str) -> Any:
    """An upstream stage's store, opened with ``opener(path, scene)``; one that is
    missing, incomplete, of another scene or made at another scale is logged and the
    stage exits 2 before any work."""
    try:
        root = opener(path, scene)
    except StoreError as e:
        log.error("%s", e)
        raise SystemExit(2) from None
    if root.attrs.get("scale") != scale:
        log.error("%s: made at scale %r, but params say scale %r; rerun %s", path, root.attrs.get("scale"), scale,
                  made_by)  # fmt: skip
        raise SystemExit(2)
    return root


@contextlib.contextmanager
def ordered_pool(
    workers: int, init: Callable[..., None], initargs: tuple, fn: Callable[[Any], Any], items: list
) -> Iterator[Iterator[Any]]:
    """``fn`` over ``items``, results in order (a store's bytes do not depend on timing):
    in this process when ``workers`` is 1, else in spawned processes each set up by
    ``init(*initargs)``; the pool is torn down on any exit."""
    if workers == 1:
        init(*initargs)
        yield map(fn, items)
        return
    pool = mp.get_context("spawn").Pool(workers, init, initargs)
    try:
        yield pool.imap(fn, items)
    finally:
        pool.terminate()
        pool.join()
