"""The JSON schemas of the Foxglove types :mod:`corral.foxglove` writes.

Generated from a table of each type's fields in Foxglove's declaration order, following
Foxglove's JSON conventions: ``time`` and ``duration`` are ``{sec, nsec}``, enums their
integer values, ``bytes`` base64 strings, every field required.
``tests/integration/test_foxglove.py`` checks the table against the definitions the
``foxglove-sdk`` package ships.
"""

from __future__ import annotations

import json
from typing import Any, Final

from corral.scan import RawSchema

__all__ = ["FOXGLOVE_ENUMS", "FOXGLOVE_TYPES", "raw_schema", "schema"]

# Foxglove's types, as (field, kind) in declaration order. Kinds: "number", "integer",
# "uint32", "boolean", "string", "bytes", "time", "duration", "enum:<Name>", a type
# name, or "[]<kind>" for an array.
FOXGLOVE_TYPES: Final[dict[str, tuple[tuple[str, str], ...]]] = {
    "Vector3": (("x", "number"), ("y", "number"), ("z", "number")),
    "Point3": (("x", "number"), ("y", "number"), ("z", "number")),
    "Quaternion": (("x", "number"), ("y", "number"), ("z", "number"), ("w", "number")),
    "Pose": (("position", "Vector3"), ("orientation", "Quaternion")),
    "Color": (("r", "number"), ("g", "number"), ("b", "number"), ("a", "number")),
    "KeyValuePair": (("key", "string"), ("value", "string")),
    "ArrowPrimitive": (("pose", "Pose"), ("shaft_length", "number"),
                       ("shaft_diameter", "number"), ("head_length", "number"),
                       ("head_diameter", "number"), ("color", "Color")),
    "CubePrimitive": (("pose", "Pose"), ("size", "Vector3"), ("color", "Color")),
    "SpherePrimitive": (("pose", "Pose"), ("size", "Vector3"), ("color", "Color")),
    "CylinderPrimitive": (("pose", "Pose"), ("size", "Vector3"), ("bottom_scale", "number"),
                          ("top_scale", "number"), ("color", "Color")),
    "LinePrimitive": (("type", "enum:LineType"), ("pose", "Pose"), ("thickness", "number"),
                      ("scale_invariant", "boolean"), ("points", "[]Point3"),
                      ("color", "Color"), ("colors", "[]Color"), ("indices", "[]uint32")),
    "TriangleListPrimitive": (("pose", "Pose"), ("points", "[]Point3"), ("color", "Color"),
                              ("colors", "[]Color"), ("indices", "[]uint32")),
    "TextPrimitive": (("pose", "Pose"), ("billboard", "boolean"), ("font_size", "number"),
                      ("scale_invariant", "boolean"), ("color", "Color"), ("text", "string")),
    "ModelPrimitive": (("pose", "Pose"), ("scale", "Vector3"), ("color", "Color"),
                       ("override_color", "boolean"), ("url", "string"),
                       ("media_type", "string"), ("data", "bytes")),
    "SceneEntity": (("timestamp", "time"), ("frame_id", "string"), ("id", "string"),
                    ("lifetime", "duration"), ("frame_locked", "boolean"),
                    ("metadata", "[]KeyValuePair"), ("arrows", "[]ArrowPrimitive"),
                    ("cubes", "[]CubePrimitive"), ("spheres", "[]SpherePrimitive"),
                    ("cylinders", "[]CylinderPrimitive"), ("lines", "[]LinePrimitive"),
                    ("triangles", "[]TriangleListPrimitive"), ("texts", "[]TextPrimitive"),
                    ("models", "[]ModelPrimitive")),
    "SceneEntityDeletion": (("timestamp", "time"), ("type", "enum:SceneEntityDeletionType"),
                            ("id", "string")),
    "SceneUpdate": (("deletions", "[]SceneEntityDeletion"), ("entities", "[]SceneEntity")),
    "FrameTransform": (("timestamp", "time"), ("parent_frame_id", "string"),
                       ("child_frame_id", "string"), ("translation", "Vector3"),
                       ("rotation", "Quaternion")),
    "FrameTransforms": (("transforms", "[]FrameTransform"),),
    "PosesInFrame": (("timestamp", "time"), ("frame_id", "string"), ("poses", "[]Pose")),
}
FOXGLOVE_ENUMS: Final[dict[str, dict[str, int]]] = {
    "LineType": {"LINE_STRIP": 0, "LINE_LOOP": 1, "LINE_LIST": 2},
    "SceneEntityDeletionType": {"MATCHING_ID": 0, "ALL": 1},
}


def _kind_schema(kind: str) -> dict[str, Any]:
    if kind.startswith("[]"):
        return {"type": "array", "items": _kind_schema(kind[2:])}
    if kind in ("number", "boolean", "string"):
        return {"type": kind}
    if kind == "integer":
        return {"type": "integer"}
    if kind == "uint32":
        return {"type": "integer", "minimum": 0}
    if kind == "bytes":
        return {"type": "string", "contentEncoding": "base64"}
    if kind in ("time", "duration"):
        sec: dict[str, Any] = {"type": "integer"}
        if kind == "time":
            sec["minimum"] = 0
        return {"type": "object", "title": kind, "properties": {
            "sec": sec, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
            "required": ["sec", "nsec"]}
    if kind.startswith("enum:"):
        name = kind[5:]
        return {"title": f"foxglove.{name}", "oneOf": [
            {"title": label, "const": value} for label, value in FOXGLOVE_ENUMS[name].items()]}
    return _object_schema(kind)


def _object_schema(name: str) -> dict[str, Any]:
    fields = FOXGLOVE_TYPES[name]
    return {"title": f"foxglove.{name}", "type": "object",
            "properties": {f: _kind_schema(k) for f, k in fields},
            "required": [f for f, _ in fields]}


def schema(name: str) -> dict[str, Any]:
    """The JSON Schema of Foxglove type ``name`` (e.g. ``SceneUpdate``), as stored in MCAP
    with encoding ``jsonschema`` under the name ``foxglove.<name>``."""
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", **_object_schema(name)}


def raw_schema(name: str) -> RawSchema:
    return RawSchema(f"foxglove.{name}", "jsonschema",
                     json.dumps(schema(name), separators=(",", ":")).encode())
