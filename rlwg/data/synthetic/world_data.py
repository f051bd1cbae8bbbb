"""The synthetic world's data, read once from ``world.json`` (shipped beside this file): each scene
family's sky and materials (``scene_families``, read by ``scene.py``) and each motion style's ranges
(``motion_styles``, read by ``trajectory.py``)."""

import json
from pathlib import Path

WORLD: dict = json.loads(Path(__file__).with_name("world.json").read_text(encoding="utf-8"))
