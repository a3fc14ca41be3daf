"""Motion tags (walk / run / jump / turn) of the CMU clips, from CMU's own descriptions.

The descriptions are those listed in the mocap folder's README (B. Hahne's compilation of
the CMU index). A clip is tagged "turn" when its description says veer, turn or side step,
"jump" for jumps, hops and leaps, "run" for runs and jogs (stops included), otherwise "walk".
"""
from __future__ import annotations

TAGS = ("walk", "run", "jump", "turn")


def _ids(subject: int, trials) -> set[str]:
    return {f"{subject:02d}_{t:02d}" for t in trials}


_JUMP = (_ids(16, [1, 2, 3, 4, 5, 6, 7, 9, 10]) | {"02_04"} | _ids(49, [2, 3, 4, 5])
         | _ids(127, [21, 22, 25, 26, 27, 28]) | _ids(118, range(1, 31)))
_TURN = (_ids(16, [11, 12, 13, 14, 17, 18, 19, 20, 23, 24, 25, 26, 27, 28, 29, 30, 37, 38, 39, 40, 41, 42, 43, 44,
                   48, 49, 50, 51, 52, 53, 54])
         | _ids(127, range(9, 17)) | {"09_12"})
_RUN = ({"02_03", "16_08", "16_57"} | _ids(9, range(1, 12)) | _ids(16, [35, 36, 45, 46, 55, 56])
        | _ids(141, [1, 2, 3]) | _ids(127, [3, 4, 5, 6, 7, 8, 17, 18, 19, 20]))


def cmu_tag(clip_id: str) -> str:
    """Tag of a CMU clip id such as ``16_17``; unknown ids default to "walk"."""
    if clip_id in _JUMP:
        return "jump"
    if clip_id in _TURN:
        return "turn"
    if clip_id in _RUN:
        return "run"
    return "walk"


def name_tag(name: str) -> str:
    """Tag from a descriptive file name (exp-map and DeepMimic clips)."""
    lower = name.lower()
    for word, tag in (("jump", "jump"), ("run", "run"), ("jog", "run"), ("turn", "turn")):
        if word in lower:
            return tag
    return "walk"
