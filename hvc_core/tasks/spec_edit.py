"""Editing a compiled MjSpec in place: runs of elements brought to new values."""
from __future__ import annotations

import mujoco


def sync(spec: mujoco.MjSpec, existing: list, wanted: list, add, update) -> None:
    """Bring a run of spec elements to `wanted`: the first ones updated in place
    (`update(element, value)`), the missing added after them (`add()`), the rest deleted.
    In place is ~20× cheaper than delete + add and keeps the elements' order. Names must
    stay unique at every assignment, so the old ones are moved out of the way first; an
    entry of `existing` may be a tuple of elements that belong together."""
    for i, el in enumerate(existing):
        for e in el if isinstance(el, tuple) else (el,):
            e.name = f"~{i}~{e.name}"
    for el, w in zip(existing, wanted):
        update(el, w)
    for el in existing[len(wanted):]:
        for e in el if isinstance(el, tuple) else (el,):
            spec.delete(e)
    for w in wanted[len(existing):]:
        update(add(), w)


def set_texture(material, texture: str) -> None:
    """A material's RGB texture (by name)."""
    textures = [""] * len(material.textures)
    textures[int(mujoco.mjtTextureRole.mjTEXROLE_RGB)] = texture
    material.textures = textures
