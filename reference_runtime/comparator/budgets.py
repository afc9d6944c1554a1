"""Budgets in golden/budgets.toml: `<metric>_max` / `<metric>_min` keys in named sections."""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

from reference_runtime.errors import InputError

# figures of one side alone (comparison.summarize): a limit on them says nothing of how far B is from A,
# so a section of such limits passed any B
ONE_SIDED_FIGURES = ("frames", "jitter_a", "jitter_b")
# the figures where more is better (B agrees with A more); every other figure is an error, which only
# an upper limit limits (a lower limit on an error, or an upper one on an agreement, passed anything)
AGREEMENT_FIGURES = ("contact_agreement",)


@dataclass
class BudgetCheck:
    metric: str
    limit: float
    kind: str  # "max" or "min"
    measured: float | None

    @property
    def passed(self) -> bool:
        if self.measured is None:
            return False
        return self.measured <= self.limit if self.kind == "max" else self.measured >= self.limit

    def to_dict(self) -> dict:
        return {"metric": self.metric, "limit": self.limit, "kind": self.kind, "measured": self.measured,
                "passed": self.passed}


def load_budgets(path) -> dict:
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except OSError as exc:
        raise InputError(path, None, f"cannot read budget file ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(path, None, f"not valid TOML ({exc})") from None
    except UnicodeDecodeError:
        raise InputError(path, None, "not valid TOML (not UTF-8 text)") from None


def budget_section(budgets: dict, dotted: str, source) -> dict[str, float]:
    node = budgets
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            raise InputError(source, dotted, f"no such budget section; sections: {', '.join(_sections(budgets))}")
        node = node[part]
    if not isinstance(node, dict):
        raise InputError(source, dotted, f"expected a table of limits, got {type(node).__name__}")
    limits = {k: v for k, v in node.items() if not isinstance(v, dict)}
    if not limits:  # a verdict with nothing to check would pass anything
        raise InputError(source, dotted, f"holds no limits; sections with limits: {', '.join(_sections(budgets))}")
    for key, value in limits.items():
        # bool is an int to Python; an infinite or NaN limit is no limit
        if (not (key.endswith("_max") or key.endswith("_min")) or isinstance(value, bool)
                or not isinstance(value, (int, float)) or not math.isfinite(value)):
            raise InputError(source, f"{dotted}.{key}", "expected a finite number under a name ending in _max or _min")
        if key.rsplit("_", 1)[0] in ONE_SIDED_FIGURES:
            raise InputError(source, f"{dotted}.{key}", "limits a figure of one side, not how far B is from A "
                                                        "(difference_jitter is the jitter B adds to A)")
        figure, kind = key.rsplit("_", 1)
        if (kind == "min") != (figure in AGREEMENT_FIGURES):
            wanted = f"{figure}_min" if figure in AGREEMENT_FIGURES else f"{figure}_max"
            raise InputError(source, f"{dotted}.{key}", f"limits nothing: {figure} is "
                                                        f"{'an agreement' if figure in AGREEMENT_FIGURES else 'an error'}, "
                                                        f"so its limit is {wanted}")
    return limits


def _sections(node: dict, prefix: str = "") -> list[str]:
    out = []
    for key, value in node.items():
        if isinstance(value, dict):
            name = f"{prefix}{key}"
            if any(not isinstance(v, dict) for v in value.values()):
                out.append(name)
            out.extend(_sections(value, name + "."))
    return out


def check_budgets(limits: dict[str, float], measured: dict[str, float]) -> list[BudgetCheck]:
    checks = []
    for key, limit in limits.items():
        metric, kind = key.rsplit("_", 1)
        checks.append(BudgetCheck(metric, float(limit), kind, measured.get(metric)))
    return checks


def budget_name(backend: str, measured_precision: str) -> str:
    """The budget section of an artifact whose graph measures `measured_precision` (the backend's
    `precision`: the runtime and the Core ML backend measure it, a card's or manifest's claim does
    not count)."""
    if backend == "coreml":
        name = measured_precision if measured_precision.startswith("coreml-") else "coreml-" + measured_precision
        return f"accuracy.{name}"
    return f"accuracy.{measured_precision}"
