"""The registry of learner methods: ``learner.method`` -> the :class:`~zforce.learner.shell.Method`
class the shell runs. A new method is a class in its own file and one line here."""

from __future__ import annotations

from zforce.learner.imitation import ImitationMethod
from zforce.learner.learner import PPOMethod
from zforce.learner.mbrl import MBRLMethod

METHODS: dict[str, type] = {"ppo": PPOMethod, "mbrl": MBRLMethod, **{kind: ImitationMethod for kind in ImitationMethod.KINDS}}


def method_class(name: str) -> type:
    try:
        return METHODS[name]
    except KeyError:
        raise SystemExit(f"learner.method = {name!r}: no such method (one of {', '.join(sorted(METHODS))})") from None
