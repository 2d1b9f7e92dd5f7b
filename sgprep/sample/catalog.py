"""The object classes synthetic rooms are built from.

The floor, wall, chair, table and bed rows use the real 3RScan v2 ids (global id, NYU40, Eigen13,
RIO27) quoted in the dataset reference; NYU40 and Eigen13 ids of the other rows are the public
NYU40/Eigen13 numbering, while their global and RIO27 ids are stand-ins, unique and consistent
across every file the generator writes.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ObjectClass:
    label: str
    global_id: int
    nyu40: int
    eigen13: int
    rio27: int
    size: tuple[float, float, float]  # nominal width, depth, height in metres
    colors: tuple[str, ...]  # attribute colour words; the first letters pick the rendered colour
    shape: str
    material: str
    states: tuple[str, ...] = ("clean",)
    affordances: tuple[str, ...] = ()


CLASSES = {c.label: c for c in [
    ObjectClass("floor", 188, 2, 5, 2, (0, 0, 0), ("beige", "gray"), "flat", "wooden", ("clean",), ("walking on",)),
    ObjectClass("wall", 503, 1, 12, 1, (0, 0, 0), ("white", "beige"), "flat", "concrete", ("clean",), ("hanging on",)),
    ObjectClass("ceiling", 98, 22, 3, 15, (0, 0, 0), ("white",), "flat", "concrete"),
    ObjectClass("chair", 85, 5, 4, 5, (0.48, 0.5, 0.9), ("brown", "black", "white"), "rectangular", "wooden",
                ("clean",), ("sitting on",)),
    ObjectClass("table", 455, 7, 10, 7, (1.4, 0.8, 0.75), ("brown", "white"), "rectangular", "wooden",
                ("clean", "messy"), ("placing items on",)),
    ObjectClass("desk", 121, 14, 10, 7, (1.2, 0.65, 0.75), ("white", "brown"), "rectangular", "wooden",
                ("clean", "messy"), ("placing items on",)),
    ObjectClass("bed", 37, 4, 1, 4, (1.6, 2.0, 0.5), ("white", "blue"), "rectangular", "fabric",
                ("tidy", "messy"), ("lying on", "sitting on")),
    ObjectClass("sofa", 437, 6, 9, 6, (1.9, 0.85, 0.8), ("gray", "blue", "green"), "rectangular", "fabric",
                ("clean",), ("sitting on", "lying on")),
    ObjectClass("cabinet", 75, 3, 6, 3, (0.9, 0.42, 0.9), ("white", "brown"), "rectangular", "wooden",
                ("closed", "open"), ("storing in",)),
    ObjectClass("shelf", 405, 15, 6, 11, (0.8, 0.35, 1.8), ("brown", "white"), "rectangular", "wooden",
                ("full", "empty"), ("placing items on",)),
    ObjectClass("nightstand", 299, 32, 6, 21, (0.45, 0.4, 0.55), ("white", "brown"), "rectangular", "wooden",
                ("closed",), ("placing items on",)),
    ObjectClass("door", 144, 8, 12, 8, (0.9, 0.04, 2.05), ("white", "brown"), "rectangular", "wooden",
                ("closed",), ("opening",)),
    ObjectClass("window", 519, 9, 13, 9, (1.2, 0.03, 1.1), ("white",), "rectangular", "glass", ("closed",)),
    ObjectClass("curtain", 113, 16, 13, 12, (1.3, 0.04, 1.6), ("red", "beige", "blue"), "flat", "fabric",
                ("open", "closed")),
    ObjectClass("picture", 337, 11, 8, 27, (0.6, 0.02, 0.45), ("black", "white"), "rectangular", "wooden",
                (), ("hanging on",)),
    ObjectClass("lamp", 264, 35, 7, 24, (0.25, 0.25, 0.5), ("white", "black"), "round", "metal",
                ("off", "on"), ("lighting",)),
    ObjectClass("pillow", 338, 18, 7, 13, (0.55, 0.35, 0.14), ("white", "yellow", "red"), "rectangular",
                "fabric", ("tidy", "messy")),
    ObjectClass("plant", 343, 40, 7, 19, (0.35, 0.35, 0.7), ("green",), "round", "organic"),
    ObjectClass("box", 51, 29, 7, 20, (0.4, 0.3, 0.3), ("brown", "white"), "rectangular", "cardboard",
                ("closed", "open"), ("storing in",)),
    ObjectClass("tv", 472, 25, 11, 17, (0.95, 0.08, 0.58), ("black",), "rectangular", "plastic", ("off",)),
]}

#: Rendered RGB for each attribute colour word.
COLOR_RGB = {
    "beige": (196, 178, 148), "gray": (128, 128, 132), "white": (226, 224, 218), "brown": (122, 84, 52),
    "black": (40, 40, 44), "blue": (58, 92, 160), "green": (64, 128, 72), "red": (168, 52, 48),
    "yellow": (214, 186, 70),
}

#: Furniture sets per room type: (label, count range, placement); ``on:<label>`` puts it on that
#: object's top, ``wall`` hangs it on a wall, ``against`` stands it against a wall.
ROOM_TYPES = {
    "bedroom": [("bed", (1, 1), "floor"), ("pillow", (1, 2), "on:bed"), ("nightstand", (1, 2), "against"),
                ("lamp", (1, 1), "on:nightstand"), ("cabinet", (1, 1), "against"), ("chair", (1, 1), "floor"),
                ("window", (1, 1), "wall"), ("curtain", (1, 1), "wall"), ("picture", (1, 2), "wall"),
                ("door", (1, 1), "wall"), ("plant", (0, 1), "floor")],
    "living room": [("sofa", (1, 1), "floor"), ("pillow", (1, 2), "on:sofa"), ("table", (1, 1), "floor"),
                    ("chair", (2, 3), "floor"), ("box", (0, 1), "on:table"), ("cabinet", (1, 1), "against"),
                    ("tv", (1, 1), "on:cabinet"), ("shelf", (1, 1), "against"), ("lamp", (0, 1), "floor"),
                    ("window", (1, 2), "wall"), ("picture", (1, 1), "wall"), ("door", (1, 1), "wall"),
                    ("plant", (1, 1), "floor")],
    "office": [("desk", (1, 2), "floor"), ("lamp", (1, 1), "on:desk"), ("box", (1, 2), "on:desk"),
               ("chair", (2, 3), "floor"), ("shelf", (1, 2), "against"), ("cabinet", (1, 1), "against"),
               ("window", (1, 1), "wall"), ("door", (1, 1), "wall"), ("picture", (0, 1), "wall"),
               ("plant", (1, 1), "floor"), ("box", (0, 1), "floor")],
}
