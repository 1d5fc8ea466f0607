"""The robot models, shipped as package data, found by name or by path.

    path = models.locate("scene")       # models/diffbot/scene.xml
    path = models.locate("diffbot")     # models/diffbot/diffbot.xml
    path = models.locate("my/robot.xml")
"""

from __future__ import annotations

import difflib
from importlib import resources
from pathlib import Path

#: short names a user can give instead of a path
NAMES = {"scene": "diffbot/scene.xml", "diffbot": "diffbot/diffbot.xml"}


def locate(name_or_path: str | Path) -> Path:
    """The MJCF file for a model name or a path. Raises FileNotFoundError naming it."""
    text = str(name_or_path)
    if text in NAMES:
        return Path(str(resources.files(__name__).joinpath(NAMES[text])))
    path = Path(text)
    if path.suffix.lower() == ".xml" or path.exists():
        if not path.is_file():
            raise FileNotFoundError(f"model file not found: {path}")
        return path
    hint = difflib.get_close_matches(text, NAMES, n=1)
    extra = f" (did you mean '{hint[0]}'?)" if hint else ""
    raise FileNotFoundError(f"unknown model '{text}'{extra}; known: {', '.join(NAMES)}, or a path to an .xml file")
