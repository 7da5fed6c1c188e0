"""Models written in the field's own languages, turned into ordinary attnplan specs.

- ``solver.model.importers.rddl``: RDDL (the IPPC language; parsed by ``pyRDDLGym``) -> a ``"factored"`` spec (a DBN
  whose CPTs are computed exactly from the CPF expressions).
- ``solver.model.importers.prism``: PRISM programs (built by ``stormpy`` with state valuations) -> an ``"explicit"``
  spec.

Both produce a plain spec dict, so the one compile pipeline of ``solver.model.spec.compile_spec`` serves them (it
dispatches ``{"kind": "rddl"}`` and ``{"kind": "prism"}`` sources through ``import_source``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from ...common.errors import InvalidModelError
from ..limits import Limits
from .sizing import check_domains, check_table

__all__ = ["IMPORT_KINDS", "check_domains", "check_table", "import_source", "remap_error"]

IMPORT_KINDS: tuple[str, ...] = ("rddl", "prism")


def import_source(d: Mapping[str, Any], limits: Any = None) -> dict[str, Any]:
    """The ordinary (``factored`` or ``explicit``) spec of an ``rddl`` or ``prism`` model source.

    ``limits`` (a ``solver.model.limits.Limits``; its defaults when None) are checked by the importers *before* they
    build anything state-sized: the product of the declared domains (before Storm builds a PRISM program or the
    product space is listed), and each RDDL CPT's and reward table's size (before it is allocated)."""
    if limits is None:
        limits = Limits()
    kind = d.get("kind")
    if kind == "rddl":
        from .rddl import rddl_to_spec

        return rddl_to_spec(d, limits)
    if kind == "prism":
        from .prism import prism_to_spec

        return prism_to_spec(d, limits)
    raise InvalidModelError("/kind", f"not an imported model kind: {kind!r}; one of {list(IMPORT_KINDS)}")


def remap_error(exc: InvalidModelError, kind: str) -> InvalidModelError:
    """An error found while compiling the generated spec, re-addressed to the field of the source it came from.

    The generated spec's variables and actions come from the instance (RDDL) or the program (PRISM); its modes
    and sensing costs from the source's own ``modes`` and ``sensing_costs`` fields; everything else from the model
    text.  The reason keeps the generated spec's pointer, so nothing is lost.
    """
    text = "/domain" if kind == "rddl" else "/program"
    where = exc.field
    top = where.split("/")[1] if where.count("/") >= 1 and where != "" else ""
    target = {"variables": "/instance" if kind == "rddl" else "/program",
              "actions": "/instance" if kind == "rddl" else "/program",
              "modes": "/modes", "sensing_costs": "/sensing_costs", "gamma": "/gamma"}.get(top, text)
    new = type(exc)(target, f"in the generated {kind} model at {where or '/'}: {exc.reason}")
    return new
