"""Procedural rooms: ``generate_scene`` makes a :class:`SceneSpec` (pure JSON data);
:class:`SceneWorld` turns one into a PyBullet world and renders :class:`Frame` views.

PyBullet is imported only when a :class:`SceneWorld` is built (or the generator checks
visibility), so importing this package stays cheap.
"""

from toolkit.scenes.generator import GENERATOR_VERSION, free_positions, generate_scene
from toolkit.scenes.spec import Furniture, ObjectInstance, SceneConfig, SceneSpec
from toolkit.scenes.world import Frame, SceneWorld

__all__ = [
    "GENERATOR_VERSION",
    "Frame",
    "Furniture",
    "ObjectInstance",
    "SceneConfig",
    "SceneSpec",
    "SceneWorld",
    "free_positions",
    "generate_scene",
]
