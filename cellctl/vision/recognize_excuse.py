"""Which scene points an instance or candidate may excuse in the others' clutter rings.

The clutter term of the verification counts the ring of scene points around a placed model that
continue its explained surface smoothly (a model fitted into a larger surface: a face of a box,
a wall). Points explained by the other accepted instances and by the other plausible candidates
do not count (parts lying against each other in a pile), and that excuse is mutual. A large
clutter box takes several model fits that each explain a piece of its faces; each of them on its
own has most of its ring on the box face continuing (clutter term 0.5-0.9 on the audit's box
distractors), and together they excuse each other's ring, so all of them pass in their context.
A true part, alone, has a ring that mostly leaves its surface (on the audit's 116 scenes, 475
true instances, none above 0.4).

So a pose whose own ring continues its surface over more than half of it (the clutter term
with nothing claimed) is a piece of a larger surface, and two such pieces do not excuse each
other: a piece is excused only by poses that are not pieces (a true part next to true
neighbours), and its points excuse only those. A flat part lying flush with a neighbour in a
pile can be a piece (a CAD part of the bench's bin 9 / seed 102: 0.53 alone); its neighbours
that are not pieces still excuse it and are excused by it.
"""
from __future__ import annotations

import numpy as np

_SMOOTH = 0.5   # clutter term alone above which a pose's explained points excuse no other pose


def excuses(chk, other=None) -> np.ndarray:
    """The all_points indices that ``chk``'s pose counts as explained for the clutter ring of the
    pose checked by ``other`` (any pose when None): its explained points, none when both are
    pieces of a larger surface (``other`` None: when ``chk``'s pose is one)."""
    if surface_piece(chk) and (other is None or surface_piece(other)):
        return chk.explained[:0]
    return chk.explained


def surface_piece(chk) -> bool:
    """Whether a pose's own ring continues its explained surface over more than half of it."""
    return chk.clutter() > _SMOOTH

