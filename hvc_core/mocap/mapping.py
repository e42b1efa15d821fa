"""Which BVH joint drives which humanoid body during retargeting.

The CMU (cgspeed) skeleton is built in. Other skeletons give a small text file with one
`bvh_joint humanoid_body` pair per line (`#` starts a comment); the root must be mapped to
`root`. `hvc mocap mapping` writes a starting one (`mapping_guess`).
"""
from __future__ import annotations

from pathlib import Path

# 19 bodies: root, legs (hip, knee, ankle, toe), spine, neck, head, arms (shoulder, elbow, wrist).
# The cgspeed files have no thorax bone (Neck sits on Spine1), so Neck1 meets upperneck.
CMU_MAPPING: dict[str, str] = {
    "Hips": "root",
    "LeftUpLeg": "lfemur", "LeftLeg": "ltibia", "LeftFoot": "lfoot", "LeftToeBase": "ltoes",
    "RightUpLeg": "rfemur", "RightLeg": "rtibia", "RightFoot": "rfoot", "RightToeBase": "rtoes",
    "Spine": "upperback", "Spine1": "thorax", "Neck1": "upperneck", "Head": "head",
    "LeftArm": "lhumerus", "LeftForeArm": "lradius", "LeftHand": "lwrist",
    "RightArm": "rhumerus", "RightForeArm": "rradius", "RightHand": "rwrist",
}


class MappingError(ValueError):
    pass


def load_mapping(path: str | Path) -> dict[str, str]:
    """Read a `bvh_joint humanoid_body` file; errors name the file and line."""
    path = Path(path)
    if not path.is_file():
        raise MappingError(f"{path}: mapping file not found")
    mapping: dict[str, str] = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) != 2:
            raise MappingError(f"{path}:{n}: expected 'bvh_joint humanoid_body', got {line!r}")
        if parts[0] in mapping:
            raise MappingError(f"{path}:{n}: BVH joint {parts[0]!r} mapped twice")
        mapping[parts[0]] = parts[1]
    if "root" not in mapping.values():
        raise MappingError(f"{path}: expected one joint mapped to the humanoid body 'root'")
    return mapping


def check_mapping(mapping: dict[str, str], bvh_names: list[str], body_names, source: str,
                  builtin: bool = False) -> None:
    """Raise MappingError if the hierarchy cannot be mapped onto the humanoid; a hierarchy
    the mapping does not fit is told how to get one that does."""
    missing = [j for j in mapping if j not in bvh_names]
    if missing:
        which = "the built-in CMU mapping" if builtin else "the mapping"
        shown = f"{missing[:4]}{f' and {len(missing) - 4} more' if len(missing) > 4 else ''}"
        raise MappingError(f"{source}: hierarchy cannot be mapped: BVH joints {shown} of {which} are not in the "
                           f"file (it has {len(bvh_names)} joints: {bvh_names[:6]}...); pass --mapping FILE: "
                           f"`hvc mocap mapping {source} --out map.txt` writes a starting one to check and edit, "
                           "and `hvc mocap mapping --help` (or the README, 'Motion capture') gives the format "
                           "and the humanoid's body names")
    bad = [b for b in mapping.values() if b not in body_names]
    if bad:
        raise MappingError(f"{source}: mapping names humanoid bodies {bad} that do not exist")
    if len(mapping) < 6:
        raise MappingError(f"{source}: expected at least 6 mapped joints, got {len(mapping)}")
