"""The input the tests hand ``solver.Agent`` and ``solver.GridConnection``, typed as their fields.

Both are dataclasses whose fields are typed as the float arrays ``__post_init__`` makes of
the input; the input itself may be anything ``numpy.array`` takes — the nested lists and
plain numbers of a scenario file — and for ``Agent.Q`` a number means Q = q·I (it sets
``Agent.q``), for ``Agent.supply`` a constant supply.  A dataclass cannot type its
``__init__`` parameters apart from its fields, so the tests say with :func:`as_field` that
they pass such input on purpose; the value is passed on untouched, so the test does what
it did.
"""

from __future__ import annotations

from typing import cast

from numpy.typing import ArrayLike

from solver.model import FloatArray


def as_field(value: ArrayLike) -> FloatArray:
    """``value`` unchanged, typed as the float array the dataclass will make of it."""
    return cast(FloatArray, value)
