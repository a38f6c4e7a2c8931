"""Free-text object descriptions of the synthetic world: what ``langocc synth`` draws and the oracle teacher reads.

The phrase sets are deliberately *not* the paper's vocabulary prompts (its appendix table: 'car', 'sedan',
'lorry', 'traffic cone.', ...): they are the kind of description a person would type as a retrieval query.
Several objects may share one description. Colour words are tied to the colour the object is rendered with.
"""
from __future__ import annotations

import numpy as np

COLOURS = {
    "red": (178, 34, 34), "white": (228, 228, 224), "black": (32, 32, 36), "silver": (170, 174, 180),
    "blue": (40, 70, 160), "green": (40, 110, 60), "yellow": (222, 186, 40), "orange": (226, 120, 30),
    "grey": (110, 112, 116), "maroon": (110, 30, 40), "beige": (196, 180, 140), "teal": (30, 128, 128),
}
"""Named colours (sRGB 0..255) for objects whose description mentions a colour."""

PHRASES: dict[str, list[str]] = {
    "car": ["a {c} hatchback", "a {c} saloon car", "a {c} estate car", "a {c} compact car", "a {c} family car",
            "a {c} taxi cab", "a {c} coupe"],
    "truck": ["a delivery lorry", "a {c} box lorry", "a {c} tipper lorry", "a removal lorry", "a {c} pickup truck"],
    "bus": ["a {c} city bus", "a {c} double-decker", "a long articulated coach", "a {c} airport shuttle bus"],
    "trailer": ["a flatbed trailer", "a boxy cargo trailer", "a {c} horse trailer", "a trailer full of timber"],
    "construction_vehicle": ["a yellow excavator", "a tracked digger", "a wheel loader with a bucket",
                             "an earth mover at the roadworks"],
    "motorcycle": ["a {c} motorbike", "a {c} sports motorbike", "a delivery moped", "a {c} scooter parked at the kerb"],
    "bicycle": ["a parked city bike", "a {c} mountain bike", "a {c} racing bike", "a bike leaning by the road"],
    "pedestrian": ["a man in a {c} jacket", "a woman in a {c} coat", "a jogger in a {c} top",
                   "a person walking on the pavement", "a pedestrian in a {c} raincoat"],
    "traffic_cone": ["an orange traffic cone", "a striped road cone", "a small roadworks cone"],
    "barrier": ["a concrete jersey barrier", "a red-and-white plastic road barrier", "a grey concrete road divider"],
    "bin": ["a green wheelie bin", "a grey rubbish bin", "a blue recycling bin"],
    "road": ["cracked asphalt road", "a dark tarmac street", "a freshly paved asphalt lane"],
    "median": ["a raised concrete median strip", "a kerbed central reservation", "a narrow traffic island"],
    "sidewalk": ["a grey paved footpath", "concrete paving slabs beside the road", "a brick-paved pavement"],
    "terrain": ["a grassy roadside verge", "a strip of mown lawn", "patchy grass and dirt"],
    "building": ["a red brick apartment block", "a glass office tower", "a white stucco house",
                 "a grey concrete warehouse", "a row of shop fronts"],
    "wall": ["a low stone wall", "a graffiti-covered concrete wall", "a brick garden wall"],
    "pole": ["a tall street lamp", "a metal lamp post", "a black signpost"],
    "tree": ["an oak tree", "a leafy plane tree", "a tall conifer", "a young birch tree"],
    "bush": ["a trimmed hedge", "a round shrub", "a flowering bush"],
}
"""Description templates per object kind; ``{c}`` is replaced by the object's colour name."""

COLOURED_KINDS = {"car": ["red", "white", "black", "silver", "blue", "green", "grey", "maroon", "beige", "teal"],
                  "truck": ["white", "red", "blue", "yellow", "green"],
                  "bus": ["red", "blue", "white", "yellow"],
                  "trailer": ["silver", "white", "grey", "maroon"],
                  "motorcycle": ["black", "red", "blue", "silver"],
                  "bicycle": ["black", "red", "blue", "green", "white"],
                  "pedestrian": ["red", "blue", "yellow", "green", "black", "orange", "white"]}
"""Colours each kind is drawn from (the rendered body colour equals the named one)."""


def describe(kind: str, rng: np.random.Generator) -> tuple[str, str | None]:
    """Draw ``(description, colour_name)`` for an object of ``kind``; the colour is None for uncoloured phrases."""
    template = PHRASES[kind][int(rng.integers(len(PHRASES[kind])))]
    colour = None
    if kind in COLOURED_KINDS:
        colour = COLOURED_KINDS[kind][int(rng.integers(len(COLOURED_KINDS[kind])))]
    if "{c}" in template:
        return template.format(c=colour), colour
    return template, colour


def visible_alternatives(kind: str, colour: str | None) -> list[str]:
    """Every description :func:`describe` can give an object of ``kind`` rendered in ``colour``, one per template.

    The renderer draws the template independently of the shape and materials, so these are the descriptions the
    object's pixels cannot tell apart (an image shows "a red car", not which of the car templates was drawn).
    ``colour`` None: the kind's templates as they stand (kinds drawn without a colour). Unknown kinds: ``[]``.
    """
    out = []
    for template in PHRASES.get(kind, []):
        if "{c}" in template:
            if colour is None:
                raise ValueError(f"kind {kind!r} has coloured templates but no colour was given")
            out.append(template.format(c=colour))
        else:
            out.append(template)
    return out
