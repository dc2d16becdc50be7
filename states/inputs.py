"""Mission inputs: the CT, its hepatic-vein annotation and the follow-up targets.

Each is named in the mission's ``inputs:`` section, checked before anything moves and loaded
as the run starts: ``{file: ...}`` reads a file (NIfTI, NRRD, MHA, or a DICOM folder for the
CT; CSV, YAML list or a 3D Slicer ``.mrk.json`` for targets), ``{backend: true}`` takes what
the backend provides (the sim's phantom), ``points:`` lists targets inline. Targets are CT
physical coordinates (LPS, mm); Slicer markups in RAS are converted.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import SimpleITK as sitk
from pydantic import BaseModel, ConfigDict, Field, model_validator

from liverfsm.plugin import Input

HV_LABELS = (1, 2, 3, 4)


class ImageSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")

    file: str | None = Field(None, description="image file, or a DICOM folder (CT only); relative to the mission")
    backend: bool = Field(False, description="take the backend's (the sim's phantom)")

    @model_validator(mode="after")
    def _one_source(self) -> "ImageSpec":
        if bool(self.file) == self.backend:
            raise ValueError("give exactly one of 'file' or 'backend: true'")
        return self


def _resolve(base_dir: str, name: str) -> Path:
    p = Path(name).expanduser()
    return p if p.is_absolute() else Path(base_dir) / p


def _read_info(path: Path) -> tuple[sitk.ImageFileReader | None, list[str]]:
    if path.is_dir():
        files = sitk.ImageSeriesReader.GetGDCMSeriesFileNames(str(path))
        if not files:
            return None, [f"{path}: folder holds no DICOM series"]
        return None, []
    if not path.exists():
        return None, [f"{path}: file not found"]
    reader = sitk.ImageFileReader()
    reader.SetFileName(str(path))
    try:
        reader.ReadImageInformation()
    except RuntimeError as exc:
        return None, [f"{path}: not an image SimpleITK can read ({str(exc).strip().splitlines()[-1][:120]})"]
    return reader, []


def _geometry_problems(path: Path, size: tuple[int, ...], spacing: tuple[float, ...], direction: tuple[float, ...]) -> list[str]:
    problems = []
    if len(size) != 3:
        problems.append(f"{path}: a {len(size)}D image; a 3D volume is needed")
        return problems
    if min(size) < 2:
        problems.append(f"{path}: size {size} is degenerate")
    if not all(np.isfinite(spacing)) or min(spacing) <= 0:
        problems.append(f"{path}: spacing {spacing} must be positive")
    D = np.asarray(direction, dtype=float).reshape(3, 3)
    if not np.all(np.isfinite(D)) or abs(abs(np.linalg.det(D)) - 1.0) > 1e-3 or not np.allclose(D.T @ D, np.eye(3), atol=1e-3):
        problems.append(f"{path}: direction matrix is not orthonormal (det {np.linalg.det(D):.3g})")
    return problems


def read_image(path: Path) -> sitk.Image:
    if path.is_dir():
        reader = sitk.ImageSeriesReader()
        reader.SetFileNames(sitk.ImageSeriesReader.GetGDCMSeriesFileNames(str(path)))
        return reader.Execute()
    return sitk.ReadImage(str(path))


def _from_backend(resources: Any, key: str) -> Any:
    defaults = resources.default_inputs() if resources is not None else {}
    if key not in defaults:
        raise ValueError(f"backend provides no {key!r}; name a file instead")
    return defaults[key]


class ImageInput(Input):
    """A volume from a file (or DICOM folder), or the backend's; checked for a sane 3D geometry."""

    Spec: ClassVar[type[BaseModel]] = ImageSpec
    key: ClassVar[str] = ""

    @classmethod
    def preflight(cls, spec: BaseModel, base_dir: str) -> list[str]:
        assert isinstance(spec, ImageSpec)
        if spec.backend:
            return []
        path = _resolve(base_dir, spec.file or "")
        reader, problems = _read_info(path)
        if reader is None or problems:
            return problems
        problems = _geometry_problems(path, reader.GetSize(), reader.GetSpacing(), reader.GetDirection())
        return problems or cls.check(read_image(path) if cls.needs_voxels else None, str(path))

    needs_voxels: ClassVar[bool] = False

    @classmethod
    def check(cls, image: sitk.Image | None, where: str) -> list[str]:
        """Content checks beyond the geometry (empty: fine)."""
        return []

    @classmethod
    def load(cls, spec: BaseModel, base_dir: str, resources: Any, loaded: dict[str, Any]) -> Any:
        assert isinstance(spec, ImageSpec)
        image = _from_backend(resources, cls.key) if spec.backend else read_image(_resolve(base_dir, spec.file or ""))
        problems = cls.check(image, "the backend's image" if spec.backend else str(spec.file))
        if problems:
            raise ValueError(problems[0])
        return image


class CtInput(ImageInput):
    """The patient's CT (HU), used for review and the surface baseline."""

    key = "ct"
    description = "CT volume (file or DICOM folder, or the backend's)"


class HVLabelInput(ImageInput):
    """The HV annotation on the CT grid (labels 1 IVC, 2 RHV, 3 MHV, 4 LHV; 5 portal vein)."""

    key = "hv_label"
    needs_voxels = True
    description = "hepatic-vein label map (file, or the backend's)"

    @classmethod
    def check(cls, image: sitk.Image | None, where: str) -> list[str]:
        if image is not None and not np.isin(sitk.GetArrayViewFromImage(image), HV_LABELS).any():
            return [f"{where}: label map has no hepatic-vein voxels (labels {', '.join(map(str, HV_LABELS))})"]
        return []


class TargetsSpec(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    points: list[tuple[float, float, float]] | None = Field(None, description="CT LPS points (mm), inline")
    file: str | None = Field(
        None, description="CSV (x,y,z per row, optional header), YAML/JSON list, the phantom's targets.json, or Slicer .mrk.json"
    )
    backend: bool = Field(False, description="the backend's (the sim phantom's default targets)")

    @model_validator(mode="after")
    def _one_source(self) -> "TargetsSpec":
        given = [self.points is not None, self.file is not None, self.backend]
        if sum(given) != 1:
            raise ValueError("give exactly one of 'points', 'file' or 'backend: true'")
        if self.points is not None and not self.points:
            raise ValueError("points: the list of targets is empty")
        return self


def read_targets(path: Path) -> np.ndarray:
    """Targets in CT LPS mm from a CSV, a YAML/JSON list, or a 3D Slicer markups file."""
    name = path.name.lower()
    if name.endswith(".mrk.json"):
        doc = json.loads(path.read_text())
        pts = []
        for markup in doc.get("markups", []):
            lps = str(markup.get("coordinateSystem", "LPS")).upper() == "LPS"
            for cp in markup.get("controlPoints", []):
                x, y, z = (float(v) for v in cp["position"])
                pts.append((x, y, z) if lps else (-x, -y, z))
        out = np.asarray(pts, dtype=float).reshape(-1, 3)
    elif name.endswith((".csv", ".txt")):
        rows = []
        with path.open(newline="") as fh:
            for row in csv.reader(fh):
                cells = [c.strip() for c in row if c.strip()]
                if not cells or cells[0].startswith("#"):
                    continue
                try:
                    rows.append([float(c) for c in cells[:3]])
                except ValueError:
                    if rows:
                        raise ValueError(f"{path}: row {row!r} is not three numbers") from None
                    continue  # a header
                if len(rows[-1]) != 3:
                    raise ValueError(f"{path}: row {row!r} needs three numbers x,y,z")
        out = np.asarray(rows, dtype=float).reshape(-1, 3)
    else:  # a YAML/JSON list, or the phantom's targets.json ({"targets_ct_mm": [...]})
        from liverfsm.yamlsource import load_yaml

        data = load_yaml(path.read_text())
        if isinstance(data, dict) and "targets_ct_mm" in data:
            data = data["targets_ct_mm"]
        out = np.asarray(data, dtype=float).reshape(-1, 3)
    if out.shape[0] == 0:
        raise ValueError(f"{path}: no targets in the file")
    if not np.all(np.isfinite(out)):
        raise ValueError(f"{path}: targets must be finite numbers")
    return out


def _inside(image: sitk.Image, points: np.ndarray) -> np.ndarray:
    ok = []
    size = np.asarray(image.GetSize())
    for p in points:
        idx = np.asarray(image.TransformPhysicalPointToContinuousIndex(tuple(float(v) for v in p)))
        ok.append(bool(np.all(idx >= -0.5) and np.all(idx <= size - 0.5)))
    return np.asarray(ok)


class TargetsInput(Input):
    """Follow-up targets, CT physical coordinates (LPS, mm), as an (n, 3) array."""

    Spec: ClassVar[type[BaseModel]] = TargetsSpec
    description = "targets: inline points, a CSV/Slicer markups file, or the backend's"

    @classmethod
    def preflight(cls, spec: BaseModel, base_dir: str) -> list[str]:
        assert isinstance(spec, TargetsSpec)
        if spec.file is None:
            return []
        path = _resolve(base_dir, spec.file)
        if not path.exists():
            return [f"{path}: file not found"]
        try:
            read_targets(path)
        except (ValueError, json.JSONDecodeError, KeyError, TypeError) as exc:
            return [str(exc) if str(path) in str(exc) else f"{path}: {exc}"]
        return []

    @classmethod
    def load(cls, spec: BaseModel, base_dir: str, resources: Any, loaded: dict[str, Any]) -> Any:
        assert isinstance(spec, TargetsSpec)
        if spec.backend:
            pts = np.asarray(_from_backend(resources, "targets"), dtype=float).reshape(-1, 3)
        elif spec.file is not None:
            pts = read_targets(_resolve(base_dir, spec.file))
        else:
            pts = np.asarray(spec.points, dtype=float).reshape(-1, 3)
        reference = loaded.get("hv_label", loaded.get("ct"))
        if reference is not None:
            outside = np.nonzero(~_inside(reference, pts))[0]
            if outside.size:
                i = int(outside[0])
                raise ValueError(f"target {i} at {pts[i].round(1).tolist()} mm lies outside the CT ({outside.size} of {len(pts)} outside)")
        return pts
