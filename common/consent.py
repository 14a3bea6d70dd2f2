"""Consent to run code a file names: the one question every import of named code asks.

A config or checkpoint can name code: a kind of another package ("package.module:kind"), an
env factory ("module:factory"), a scripted team's function, an expert policy. What the caller
wrote itself (its own config file, its own Python) is its to run. What a checkpoint names came
from whoever wrote that file, and a frozen team's checkpoint names more checkpoints, to any
depth: such names are imported only when the caller said so (`--allow-code`,
`allow_code=True`).

`import_named` is where every such import happens; `scope` is how an entry point (a command,
`MARL.load`) gives its answer, and `reading` marks the names read from one checkpoint. A name
the caller imported itself in this process (its own config named it) stays allowed when a
checkpoint names it again, as does this package's own code: neither runs anything the caller
did not already accept.
"""

from __future__ import annotations

import contextlib
import contextvars
import importlib
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from types import ModuleType

from marl_zenoh.errors import CodeRefused


@dataclass(frozen=True)
class Scope:
    allowed: bool = False
    """Whether the caller consents to code its checkpoints name."""
    flag: str = "--allow-code"
    """How the caller would give consent, for the refusal's text."""
    source: str = ""
    """The checkpoint whose names are being read; "" for the caller's own."""


_NONE = Scope()
OWN_PACKAGE = "marl_zenoh."  # this package's own modules (its games): no new code to consent to
_scope: contextvars.ContextVar[Scope | None] = contextvars.ContextVar("consent", default=None)
_own: set[str] = set()  # names imported for the caller's own configs
_own_lock = threading.Lock()


@contextlib.contextmanager
def scope(allowed: bool, flag: str = "--allow-code", source: str = "") -> Iterator[Scope]:
    """The caller's answer for everything done inside: whether code named by checkpoints may
    be imported, and (`source`) a checkpoint whose names are read throughout."""
    token = _scope.set(Scope(allowed, flag, source or current().source))
    try:
        yield current()
    finally:
        _scope.reset(token)


@contextlib.contextmanager
def within(answer: Scope) -> Iterator[None]:
    """`answer` in force inside: one a caller gave earlier and an object kept (MARL.load's)."""
    token = _scope.set(answer)
    try:
        yield
    finally:
        _scope.reset(token)


@contextlib.contextmanager
def reading(source: str) -> Iterator[None]:
    """Names read inside come from the checkpoint `source`, under the caller's answer."""
    now = current()
    token = _scope.set(Scope(now.allowed, now.flag, source))
    try:
        yield
    finally:
        _scope.reset(token)


def current() -> Scope:
    """The answer in force here (outside every scope: nothing allowed, nothing being read)."""
    return _scope.get() or _NONE


def check(name: str, what: str) -> None:
    """CodeRefused unless code `name` (described as `what`, e.g. "roster.b.kind = 'm:k'") may
    be imported here."""
    s = current()
    if not s.source or s.allowed or name.startswith(OWN_PACKAGE):
        return
    with _own_lock:
        if name in _own:
            return
    raise CodeRefused(
        f"{s.source} names code to import ({what}): pass {s.flag} if you trust where the "
        "checkpoint came from"
    )


def import_named(module: str, name: str, what: str) -> ModuleType:
    """`module` imported for the code `name` ("module:attr"), if the caller consents
    (check); its own errors propagate as the import raised them."""
    check(name, what)
    loaded = importlib.import_module(module)
    if not current().source:
        with _own_lock:
            _own.add(name)
    return loaded
