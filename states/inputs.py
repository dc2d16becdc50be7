"""Mission inputs: the CT, its hepatic-vein annotation and the follow-up targets.

Each is named in the mission's ``inputs:`` section, checked before anything moves and loaded
as the run starts: ``{file: ...}`` reads a file (NIfTI, NRRD, MHA, or a DICOM folder for the
CT; CSV, YAML list or a 3D Slicer ``.mrk.json`` for targets), ``{backend: true}`` takes what
the backend provides (the sim's phantom), ``points:`` lists targets inline. Targets are CT
physical coordinates (LPS, mm); Slicer markups in RAS are converted.

Files are read strictly (docs/reliability.md): only regular files (and DICOM folders) are
opened; a target file accounts for every row (CSV: ``#`` comments and blank lines, at most
one header ``x,y,z`` or ``x_mm,y_mm,z_mm`` as the first row, then exactly three numbers a row;
YAML/JSON: a list of ``[x, y, z]``; Slicer: ``coordinateSystem`` LPS or RAS, every control
point placed), at most :data:`MAX_TARGETS`; the label map must share the CT's grid; a volume
must be scalar and hold finite voxels, and must not declare more voxels than its file can
hold. Error messages quote at most a short excerpt of a file.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import SimpleITK as sitk
from pydantic import BaseModel, ConfigDict, Field, model_validator

from liverfsm.files import FileProblem, excerpt, read_regular_text, require_regular
from liverfsm.plugin import Input

HV_LABELS = (1, 2, 3, 4)
MAX_TARGETS = 1000  # the paper images 100 (a 10 x 10 grid)
MAX_VOXELS = 1 << 30  # 1024^3: far beyond a clinical CT (512 x 512 x ~1000)
# deflate cannot compress more than about 1032:1, so a gzip volume declaring more voxel bytes
# than this many times its file size is a lying header (an ITK memory bomb)
MAX_COMPRESSION_RATIO = 1100
CSV_HEADERS = (("x", "y", "z"), ("x_mm", "y_mm", "z_mm"))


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
    try:
        st = require_regular(path, folder_ok=True)
    except FileProblem as exc:
        return None, [str(exc)]
    if path.is_dir():
        return None, _dicom_problems(path)
    reader = sitk.ImageFileReader()
    reader.SetFileName(str(path))
    try:
        reader.ReadImageInformation()
    except RuntimeError as exc:
        return None, [f"{path}: not an image SimpleITK can read ({excerpt(str(exc).strip().splitlines()[-1], 120)})"]
    return reader, _content_problems(path, reader, st.st_size)


def _dicom_problems(path: Path) -> list[str]:
    """A DICOM folder: regular files only, exactly one series."""
    for entry in path.iterdir():
        try:
            require_regular(entry, folder_ok=True)
        except FileProblem as exc:
            return [str(exc)]
    series = sitk.ImageSeriesReader.GetGDCMSeriesIDs(str(path))
    if not series:
        return [f"{path}: folder holds no DICOM series"]
    if len(series) > 1:
        return [f"{path}: folder holds {len(series)} DICOM series ({', '.join(excerpt(s, 64) for s in series[:4])}); name one series' folder"]
    return []


def _content_problems(path: Path, reader: sitk.ImageFileReader, file_bytes: int) -> list[str]:
    """A scalar volume whose header does not declare more voxels than the file can hold."""
    components = reader.GetNumberOfComponents()
    if components != 1:
        return [f"{path}: {components} components a voxel (RGB or vector); a scalar volume is needed"]
    voxels = int(np.prod([int(n) for n in reader.GetSize()], dtype=object))
    if voxels > MAX_VOXELS:
        return [f"{path}: the header declares {voxels:.3g} voxels, more than the {MAX_VOXELS:.3g} a volume may have"]
    declared = voxels * _pixel_bytes(reader)
    detached = path.name.lower().endswith((".mhd", ".hdr"))  # voxels in another file
    if not detached and declared > MAX_COMPRESSION_RATIO * max(file_bytes, 1):
        return [f"{path}: the header declares {declared / 1e6:.3g} MB of voxels in a {file_bytes / 1e3:.3g} kB file"]
    return []


def _pixel_bytes(reader: sitk.ImageFileReader) -> int:
    name = sitk.GetPixelIDValueAsString(reader.GetPixelID())
    for key, size in (("64-bit", 8), ("32-bit", 4), ("16-bit", 2), ("8-bit", 1)):
        if key in name:
            return size
    return 8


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
    """A checked volume: the same checks as validation (regular file, one series, scalar, sizes)."""
    reader, problems = _read_info(path)
    if problems:
        raise ValueError(problems[0])
    if path.is_dir():
        series = sitk.ImageSeriesReader()
        series.SetFileNames(sitk.ImageSeriesReader.GetGDCMSeriesFileNames(str(path)))
        image = series.Execute()
    else:
        image = sitk.ReadImage(str(path))
    if image.GetNumberOfComponentsPerPixel() != 1:
        raise ValueError(f"{path}: {image.GetNumberOfComponentsPerPixel()} components a voxel; a scalar volume is needed")
    return image


def _from_backend(resources: Any, key: str) -> Any:
    defaults = resources.default_inputs() if resources is not None else {}
    if key not in defaults:
        raise ValueError(f"backend provides no {key!r}; name a file instead")
    return defaults[key]


Grid = tuple[tuple[int, ...], tuple[float, ...], tuple[float, ...], tuple[float, ...]]  # size, spacing, origin, direction


def grid_mismatch(a: sitk.Image, b: sitk.Image) -> str | None:
    """How image ``b``'s voxel grid differs from ``a``'s (size, spacing, origin, direction), or None."""
    return _grid_difference(
        (a.GetSize(), a.GetSpacing(), a.GetOrigin(), a.GetDirection()), (b.GetSize(), b.GetSpacing(), b.GetOrigin(), b.GetDirection())
    )


def _grid_difference(a: Grid, b: Grid, tol_mm: float = 1e-3) -> str | None:
    if tuple(a[0]) != tuple(b[0]):
        return f"size {tuple(b[0])} against {tuple(a[0])}"
    if not np.allclose(a[1], b[1], atol=tol_mm):
        return f"spacing {np.round(b[1], 4).tolist()} against {np.round(a[1], 4).tolist()} mm"
    if not np.allclose(a[2], b[2], atol=tol_mm):
        return f"origin {np.round(b[2], 3).tolist()} against {np.round(a[2], 3).tolist()} mm"
    if not np.allclose(a[3], b[3], atol=1e-6):
        return "direction matrices differ"
    return None


class ImageInput(Input):
    """A volume from a file (or DICOM folder), or the backend's; checked for a sane 3D geometry."""

    Spec: ClassVar[type[BaseModel]] = ImageSpec
    key: ClassVar[str] = ""
    after: ClassVar[tuple[str, ...]] = ()  # inputs loaded first (the engine orders by this)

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
    needs_voxels = True
    description = "CT volume (file or DICOM folder, or the backend's)"

    @classmethod
    def check(cls, image: sitk.Image | None, where: str) -> list[str]:
        if image is not None and not np.isfinite(sitk.GetArrayViewFromImage(image)).any():
            return [f"{where}: the CT holds no finite voxel (all NaN or inf)"]
        return []


class HVLabelInput(ImageInput):
    """The HV annotation on the CT grid (labels 1 IVC, 2 RHV, 3 MHV, 4 LHV; 5 portal vein)."""

    key = "hv_label"
    needs_voxels = True
    after = ("ct",)
    description = "hepatic-vein label map (file, or the backend's)"

    @classmethod
    def cross_preflight(cls, spec: BaseModel, base_dir: str, others: dict[str, BaseModel]) -> list[str]:
        """The label map on the CT's grid, from the two headers (when both are files)."""
        ct = others.get("ct")
        if not (isinstance(spec, ImageSpec) and isinstance(ct, ImageSpec) and spec.file and ct.file):
            return []
        paths = [_resolve(base_dir, ct.file), _resolve(base_dir, spec.file)]
        if any(p.is_dir() for p in paths):
            return []  # a DICOM CT: compared when the run loads it
        grids: list[Grid] = []
        for p in paths:
            reader = sitk.ImageFileReader()
            reader.SetFileName(str(p))
            reader.ReadImageInformation()
            grids.append((reader.GetSize(), reader.GetSpacing(), reader.GetOrigin(), reader.GetDirection()))
        problem = _grid_difference(grids[0], grids[1])
        return [f"{paths[1]}: not on the CT's grid: {problem}"] if problem else []

    @classmethod
    def load(cls, spec: BaseModel, base_dir: str, resources: Any, loaded: dict[str, Any]) -> Any:
        image = super().load(spec, base_dir, resources, loaded)
        ct = loaded.get("ct")
        if ct is not None:
            problem = grid_mismatch(ct, image)
            if problem:
                raise ValueError(f"{getattr(spec, 'file', None) or 'the label map'}: not on the CT's grid: {problem}")
        return image

    @classmethod
    def check(cls, image: sitk.Image | None, where: str) -> list[str]:
        if image is not None and not np.isin(sitk.GetArrayViewFromImage(image), HV_LABELS).any():
            return [f"{where}: label map has no hepatic-vein voxels (labels {', '.join(map(str, HV_LABELS))})"]
        return []


class TargetsSpec(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    points: list[tuple[float, float, float]] | None = Field(None, max_length=MAX_TARGETS, description="CT LPS points (mm), inline")
    file: str | None = Field(
        None,
        description="CSV (x,y,z per row; '#' comments; optional first-row header x,y,z or x_mm,y_mm,z_mm), "
        "YAML/JSON list of [x, y, z], the phantom's targets.json, or Slicer .mrk.json (LPS or RAS)",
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
    """Targets in CT LPS mm from a CSV, a YAML/JSON list, or a 3D Slicer markups file.

    Every row or point is accounted for (a target, a comment, or the one header) and every
    problem is a ValueError naming the file and the row; at most MAX_TARGETS targets.
    """
    text = read_regular_text(path)
    name = path.name.lower()
    if name.endswith(".mrk.json"):
        pts = _slicer_points(path, text)
    elif name.endswith((".csv", ".txt")):
        pts = _csv_points(path, text)
    else:  # a YAML/JSON list, or the phantom's targets.json ({"targets_ct_mm": [...]})
        pts = _list_points(path, text)
    if not pts:
        raise ValueError(f"{path}: no targets in the file")
    out = np.asarray(pts, dtype=float).reshape(-1, 3)
    if not np.all(np.isfinite(out)):
        raise ValueError(f"{path}: targets must be finite numbers")
    return out


def _count_ok(path: Path, n: int) -> None:
    if n > MAX_TARGETS:
        raise ValueError(f"{path}: more than {MAX_TARGETS} targets")


def _csv_points(path: Path, text: str) -> list[tuple[float, float, float]]:
    pts: list[tuple[float, float, float]] = []
    first = True
    for line_no, row in enumerate(csv.reader(text.splitlines()), start=1):
        cells = [c.strip() for c in row]
        if not any(cells) or cells[0].startswith("#"):
            continue
        try:
            numbers = [float(c) for c in cells]
        except ValueError:
            numbers = None
        if numbers is None and first and tuple(c.lower() for c in cells) in CSV_HEADERS:
            first = False
            continue
        first = False
        if numbers is None or len(numbers) != 3:
            raise ValueError(f"{path}:{line_no}: row {excerpt(','.join(row))!r} is not three numbers x,y,z (a header must be x,y,z or x_mm,y_mm,z_mm)")
        pts.append((numbers[0], numbers[1], numbers[2]))
        _count_ok(path, len(pts))
    return pts


def _list_points(path: Path, text: str) -> list[tuple[float, float, float]]:
    from liverfsm.yamlsource import load_yaml

    import yaml

    try:
        data = load_yaml(text)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        raise ValueError(f"{path}:{mark.line + 1 if mark else 1}: YAML syntax error: {excerpt(str(exc.problem or ''), 80)}") from None
    except (yaml.YAMLError, ValueError) as exc:
        raise ValueError(f"{path}:1: not a YAML/JSON list of targets ({excerpt(str(exc), 80)})") from None
    if isinstance(data, dict) and set(data) >= {"targets_ct_mm"}:
        data = data["targets_ct_mm"]
    if not isinstance(data, list):
        raise ValueError(f"{path}: expected a list of [x, y, z] targets, found a {type(data).__name__}")
    _count_ok(path, len(data))
    pts = []
    for i, item in enumerate(data):
        pts.append(_xyz(item, f"{path}: target {i}"))
    return pts


def _xyz(item: Any, where: str) -> tuple[float, float, float]:
    if not isinstance(item, (list, tuple)) or len(item) != 3 or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in item):
        raise ValueError(f"{where}: {excerpt(repr(item))} is not three numbers [x, y, z]")
    return float(item[0]), float(item[1]), float(item[2])


def _slicer_points(path: Path, text: str) -> list[tuple[float, float, float]]:
    """A Slicer markups file: every control point placed, its coordinate system LPS or RAS."""
    try:
        doc = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as exc:
        line = getattr(exc, "lineno", 1)
        raise ValueError(f"{path}:{line}: not valid JSON ({excerpt(getattr(exc, 'msg', str(exc)), 60)})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("markups"), list):
        raise ValueError(f"{path}: a Slicer markups file is a mapping with a 'markups' list")
    pts = []
    for m, markup in enumerate(doc["markups"]):
        if not isinstance(markup, dict) or not isinstance(markup.get("controlPoints", []), list):
            raise ValueError(f"{path}: markups[{m}] is not a markup with a 'controlPoints' list")
        system = markup.get("coordinateSystem", "LPS")
        if system not in ("LPS", "RAS"):
            raise ValueError(f"{path}: markups[{m}].coordinateSystem {excerpt(repr(system))} is neither 'LPS' nor 'RAS'")
        for c, cp in enumerate(markup.get("controlPoints", [])):
            where = f"{path}: markups[{m}].controlPoints[{c}]"
            if not isinstance(cp, dict) or "position" not in cp:
                raise ValueError(f"{where} has no position")
            status = cp.get("positionStatus", "defined")
            if status != "defined":
                raise ValueError(f"{where} is not placed (positionStatus {excerpt(repr(status))}); place or delete it")
            x, y, z = _xyz(cp["position"], where)
            pts.append((x, y, z) if system == "LPS" else (-x, -y, z))
            _count_ok(path, len(pts))
    return pts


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
    after: ClassVar[tuple[str, ...]] = ("ct", "hv_label")  # the inside-the-CT check needs them
    description = "targets: inline points, a CSV/Slicer markups file, or the backend's"

    @classmethod
    def preflight(cls, spec: BaseModel, base_dir: str) -> list[str]:
        assert isinstance(spec, TargetsSpec)
        if spec.file is None:
            return []
        path = _resolve(base_dir, spec.file)
        try:
            read_targets(path)
        except (ValueError, OSError) as exc:
            return [str(exc) if str(exc).startswith(str(path)) else f"{path}: {excerpt(str(exc), 120)}"]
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
