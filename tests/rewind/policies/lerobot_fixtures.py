"""The committed LeRobot fixtures (tests/artifacts/lerobot/<case>/) and how to lay them out.

Pure numpy + safetensors: tools/make_lerobot_fixtures.py (run beside LeRobot) imports this file
too, so the fixture writer and the tests share one definition of the compact storage.

A case holds the ``pretrained_model/`` LeRobot saved and the reference outputs LeRobot computed
(``reference.safetensors`` + ``reference.json``). A ResNet backbone is 45 MB of float32, so for
camera cases the backbone tensors are not stored: the fixture writer set them, inside LeRobot's
model before LeRobot saved it, to `backbone_tensor` of a seed (numpy's legacy RandomState, whose
streams numpy keeps stable), and stores ``model.partial.safetensors`` (every other tensor, as
LeRobot wrote them) with ``backbone.json`` (the seed and a content digest of LeRobot's complete
file). `materialize` puts the complete ``model.safetensors`` back and checks that digest, so the
importer always reads exactly the tensors LeRobot saved.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import zlib
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file, save_file

FIXTURES = Path(__file__).resolve().parents[2] / "artifacts" / "lerobot"
PARTIAL = "model.partial.safetensors"
RECIPE = "backbone.json"


def backbone_tensor(name: str, shape: tuple[int, ...], seed: int) -> np.ndarray:
    """A deterministic float32 value for one backbone tensor, sized so activations stay O(1)."""
    rng = np.random.RandomState((zlib.crc32(name.encode()) ^ seed) & 0x7FFFFFFF)
    leaf = name.rsplit(".", 1)[-1]
    if len(shape) == 4:  # conv weight: He-normal
        fan_in = shape[1] * shape[2] * shape[3]
        return (rng.standard_normal(shape) * np.sqrt(2.0 / fan_in)).astype(np.float32)
    if leaf == "weight":
        return (1.0 + 0.1 * rng.standard_normal(shape)).astype(np.float32)
    if leaf == "running_var":
        return rng.uniform(0.5, 1.5, shape).astype(np.float32)
    return (0.1 * rng.standard_normal(shape)).astype(np.float32)


def content_digest(tensors: Mapping[str, np.ndarray]) -> str:
    """sha-256 over (name, dtype, shape, bytes) of every tensor, in name order."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        a = np.ascontiguousarray(tensors[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def is_backbone(name: str) -> bool:
    return name.startswith("model.backbone.")


def cases(root: Path = FIXTURES) -> list[Path]:
    return sorted(p for p in root.iterdir() if (p / "reference.json").is_file()) if root.is_dir() else []


def materialize(case: Path, out: Path) -> Path:
    """The case's complete LeRobot ``pretrained_model/`` under ``out``; returns its path."""
    src = case / "pretrained_model"
    dst = out / case.name / "pretrained_model"
    shutil.copytree(src, dst)
    recipe_path = dst / RECIPE
    if not recipe_path.exists():
        return dst
    recipe = json.loads(recipe_path.read_text())
    tensors = dict(load_file(dst / PARTIAL))
    for name, shape in recipe["shapes"].items():
        tensors[name] = backbone_tensor(name, tuple(shape), int(recipe["seed"]))
    if content_digest(tensors) != recipe["content_digest"]:
        raise AssertionError(f"{case}: rebuilt weights differ from the ones LeRobot saved")
    save_file(tensors, str(dst / "model.safetensors"), metadata={"format": "pt"})
    (dst / PARTIAL).unlink()
    recipe_path.unlink()
    return dst


def compact(pretrained: Path, seed: int) -> dict[str, object]:
    """Replace ``pretrained``'s model.safetensors by the partial file + recipe (fixture writer)."""
    tensors = load_file(pretrained / "model.safetensors")
    shapes = {k: list(v.shape) for k, v in tensors.items() if is_backbone(k)}
    for name, shape in shapes.items():
        want = backbone_tensor(name, tuple(shape), seed)
        if not np.array_equal(tensors[name], want):
            raise AssertionError(f"{name}: LeRobot saved another value than the seeded one")
    recipe = {"seed": seed, "shapes": shapes, "content_digest": content_digest(tensors)}
    save_file({k: v for k, v in tensors.items() if not is_backbone(k)}, str(pretrained / PARTIAL))
    (pretrained / "model.safetensors").unlink()
    (pretrained / RECIPE).write_text(json.dumps(recipe, indent=1, sort_keys=True) + "\n")
    return recipe
