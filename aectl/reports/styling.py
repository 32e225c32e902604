"""How the report figures look: colours, markers and line styles per series, sizes, words.

    series_looks(names)   a Look (colour, marker, line style) per series name
    axis_words(param)     a parameter as an axis says it: "Expert learning rate"
    REFERENCES            horizontal reference lines per environment (Bimodal: 1.5 and 1.0)

Colours come from Paul Tol's "muted" scheme, which stays distinguishable with the common forms
of colour blindness and in grey print; a series also gets its own marker, and its own line style
unless line styles carry a meaning in the figure. They do when a method is evaluated two ways:
``X (sample action)`` and ``X (mean action)`` are one method, so they share a colour and a
marker, and the study's convention tells them apart: solid for the sampled action, dashed for the
mean action. Every other series of such a figure is solid.

Sizes are a paper's: one column is 3.5 inches wide, two columns 7; fonts are 7 to 8 points at
those sizes, which is what a printed figure's text should be.
"""

from __future__ import annotations

import dataclasses
import re

# Paul Tol's muted scheme (9 colours) and black: ten series before a colour repeats.
# The pale ones (cyan, sand) come late: with few series every line is a strong colour.
PALETTE = ("#332288", "#CC6677", "#117733", "#882255", "#44AA99", "#999933", "#AA4499", "#88CCEE",
           "#DDCC77", "#000000")
MARKERS = ("o", "s", "^", "D", "v", "P", "X", "<", ">", "*")
LINE_STYLES = ("-", "--", "-.", ":")
WAY_STYLES = {"sample": "-", "mean": "--"}

ONE_COLUMN = 3.5           # inches
TWO_COLUMNS = 7.0
FONT = 8                   # titles and axis labels, points
SMALL_FONT = 7             # ticks, legend, the note under a figure
MARKERS_PER_CURVE = 6      # a curve of 150 points gets a marker every 25 points, not 150 markers

# Reference lines (value, what it is) drawn on every panel of an environment.
REFERENCES = {"Bimodal": ((1.5, "optimal action"), (1.0, "sub-optimal action"))}

_WAY = re.compile(r"^(?P<method>.*?) \((?P<way>sample|mean) action\)(?P<rest>.*)$")

_WORDS = {"actor_lr": "Actor learning rate", "expert_lr": "Expert learning rate",
          "critic_lr": "Critic learning rate", "value_lr": "Expert or critic learning rate"}


@dataclasses.dataclass(frozen=True)
class Look:
    color: str
    marker: str
    linestyle: str


def method_and_way(name: str) -> tuple[str, str | None]:
    """("Actor-Critic", "mean") for "Actor-Critic (mean action)"; (name, None) for any other name."""
    found = _WAY.match(name)
    if not found:
        return name, None
    return found["method"] + found["rest"], found["way"]


def series_looks(names: list[str], styles: dict[str, str] | None = None) -> dict[str, Look]:
    """A look per series name, in order; ``styles`` fixes a series' line style (the catalogue's)."""
    styles = styles or {}
    names = list(dict.fromkeys(names))
    split = {name: method_and_way(name) for name in names}
    methods = list(dict.fromkeys(method for method, _ in split.values()))
    ways: dict[str, set] = {}
    for method, way in split.values():
        ways.setdefault(method, set()).add(way)
    two_ways = any(len(found) > 1 for found in ways.values())
    looks = {}
    for name in names:
        method, way = split[name]
        i = methods.index(method)
        if name in styles:
            style = styles[name]
        elif way is not None:
            style = WAY_STYLES[way]
        else:
            style = "-" if two_ways else LINE_STYLES[i % len(LINE_STYLES)]
        looks[name] = Look(PALETTE[i % len(PALETTE)], MARKERS[i % len(MARKERS)], style)
    return looks


def axis_words(param: str) -> str:
    """A swept parameter as words for an axis label."""
    if param in _WORDS:
        return _WORDS[param]
    words = param.replace("_", " ").replace(" lr", " learning rate")
    return words[:1].upper() + words[1:]


def figure_width(panels_across: int) -> float:
    return ONE_COLUMN if panels_across <= 1 else TWO_COLUMNS
