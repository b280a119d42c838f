"""``nrusd check``: USD's own validators (``pxr.UsdValidation``) plus nrusd's layer rules.

usd-core ships no ComplianceChecker and no usdchecker; UsdValidation covers
stage metadata, composition, encapsulation, skel and shading rules. nrusd adds:

* ``nrusd:metadata`` -- timeCodesPerSecond and the start/end time codes are
  authored on a layer with time samples; provenance is present (warning).
* ``nrusd:sampleCounts`` -- at every time code the arrays that must match the
  points (ids, vertex widths and primvars, curve vertex counts, mesh indices,
  wind-field cells) do match.
* ``nrusd:schemaTypes`` -- every prim type and applied API schema is known to
  the schema registry (the nrusd plugin is registered by this package).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pxr import Usd, UsdGeom, UsdValidation

from nrusd.errors import LayerContentError
from nrusd.usd.layer import open_stage

ERROR, WARNING = "error", "warning"


@dataclass(frozen=True)
class Problem:
    """One finding of ``nrusd check``."""

    severity: str  # "error" or "warning"
    file: str
    prim: str
    message: str
    rule: str

    def __str__(self) -> str:
        return f"{self.file}: {self.prim}: {self.message} ({self.rule})"


def _validator_problems(stage: Usd.Stage, file: str) -> list[Problem]:
    registry = UsdValidation.ValidationRegistry()
    context = UsdValidation.ValidationContext(registry.GetOrLoadAllValidators())
    problems = []
    for error in context.Validate(stage):
        if error.HasNoError():
            continue
        severity = ERROR if error.GetType() == UsdValidation.ValidationErrorType.Error else WARNING
        sites = [site.GetPrim().GetPath() if site.IsPrim() else site.GetPropertySpec().path if site.GetPropertySpec() else "/" for site in error.GetSites()]
        validator = error.GetValidator()
        rule = validator.GetMetadata().name if validator else error.GetName()
        message = " ".join(error.GetMessage().split())
        problems.append(Problem(severity, file, str(sites[0]) if sites else "/", message, rule))
    return problems


def _metadata_problems(stage: Usd.Stage, file: str) -> list[Problem]:
    layer = stage.GetRootLayer()
    problems = []
    has_samples = any(
        attr.GetNumTimeSamples() > 0 for prim in stage.Traverse() for attr in prim.GetAuthoredAttributes()
    )
    if has_samples:
        for present, what in (
            (layer.HasTimeCodesPerSecond(), "timeCodesPerSecond"),
            (layer.HasStartTimeCode(), "startTimeCode"),
            (layer.HasEndTimeCode(), "endTimeCode"),
        ):
            if not present:
                problems.append(Problem(ERROR, file, "/", f"layer has time samples but no {what}", "nrusd:metadata"))
    if "nrusd" not in layer.customLayerData:
        problems.append(Problem(WARNING, file, "/", "no nrusd provenance in customLayerData", "nrusd:metadata"))
    return problems


def _length(value) -> int:
    return 0 if value is None else len(value)


def _sample_times(*attrs: Usd.Attribute) -> list[float]:
    """Union of the attributes' time samples; the default time alone if none is time-sampled."""
    times = set()
    for attr in attrs:
        if attr and attr.HasAuthoredValue():
            times.update(attr.GetTimeSamples())
    return sorted(times) or [Usd.TimeCode.Default().GetValue()]


def _at(attr: Usd.Attribute, time: float):
    if not attr or not attr.HasAuthoredValue():
        return None
    return attr.Get(Usd.TimeCode(time)) if np.isfinite(time) else attr.Get()


def _count_problems(prim: Usd.Prim, file: str) -> list[Problem]:
    path = str(prim.GetPath())
    problems: list[Problem] = []

    def report(time, message):
        when = "" if not np.isfinite(time) else f" at time {time:g}"
        problems.append(Problem(ERROR, file, path, message + when, "nrusd:sampleCounts"))

    if prim.IsA(UsdGeom.PointBased):
        point_based = UsdGeom.PointBased(prim)
        points_attr = point_based.GetPointsAttr()
        vertex_attrs = []
        element_size = {}  # primvars with elementSize > 1 (e.g. skel:jointIndices) hold that many values per point
        if prim.IsA(UsdGeom.Points):
            vertex_attrs.append(UsdGeom.Points(prim).GetIdsAttr())
        for primvar in UsdGeom.PrimvarsAPI(prim).GetPrimvars():
            if primvar.GetInterpolation() in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying) and not primvar.IsIndexed():
                if not prim.IsA(UsdGeom.Curves) or primvar.GetInterpolation() == UsdGeom.Tokens.vertex:
                    vertex_attrs.append(primvar.GetAttr())
                    element_size[primvar.GetAttr().GetName()] = primvar.GetElementSize()
        extra = [UsdGeom.Curves(prim).GetCurveVertexCountsAttr()] if prim.IsA(UsdGeom.Curves) else []
        if prim.IsA(UsdGeom.Mesh):
            mesh = UsdGeom.Mesh(prim)
            extra += [mesh.GetFaceVertexCountsAttr(), mesh.GetFaceVertexIndicesAttr()]
        for time in _sample_times(points_attr, *vertex_attrs, *extra):
            points = _at(points_attr, time)
            n_points = _length(points)
            for attr in vertex_attrs:
                value = _at(attr, time)
                expected = n_points * element_size.get(attr.GetName(), 1)
                if value is not None and len(value) != expected:
                    report(time, f"{attr.GetName()} has {len(value)} values for {n_points} points")
            if prim.IsA(UsdGeom.Curves):
                counts = _at(UsdGeom.Curves(prim).GetCurveVertexCountsAttr(), time)
                if counts is not None and int(np.sum(counts)) != n_points:
                    report(time, f"curveVertexCounts sum to {int(np.sum(counts))} for {n_points} points")
            if prim.IsA(UsdGeom.Mesh):
                counts = _at(UsdGeom.Mesh(prim).GetFaceVertexCountsAttr(), time)
                indices = _at(UsdGeom.Mesh(prim).GetFaceVertexIndicesAttr(), time)
                if counts is not None and indices is not None and int(np.sum(counts)) != len(indices):
                    report(time, f"faceVertexCounts sum to {int(np.sum(counts))} for {len(indices)} indices")
                if indices is not None and len(indices) and (max(indices) >= n_points or min(indices) < 0):
                    report(time, f"faceVertexIndices reach outside the {n_points} points")
    if prim.GetTypeName() == "NrWindField":
        dims = _at(prim.GetAttribute("dimensions"), float("nan"))
        n_cells = int(np.prod(dims)) if dims is not None else 0
        for name in ("vel", "tke"):
            attr = prim.GetAttribute(name)
            for time in _sample_times(attr):
                value = _at(attr, time)
                if value is not None and len(value) != n_cells:
                    report(time, f"{name} has {len(value)} values for {n_cells} cells")
    return problems


def _schema_problems(prim: Usd.Prim, file: str) -> list[Problem]:
    problems = []
    type_name = prim.GetTypeName()
    if type_name and Usd.SchemaRegistry.GetTypeFromName(type_name).isUnknown:
        problems.append(Problem(ERROR, file, str(prim.GetPath()), f"unknown prim type {type_name}", "nrusd:schemaTypes"))
    for api in prim.GetPrimTypeInfo().GetAppliedAPISchemas():
        schema_name = api.split(":")[0]
        if Usd.SchemaRegistry.GetTypeFromSchemaTypeName(schema_name).isUnknown:
            problems.append(Problem(ERROR, file, str(prim.GetPath()), f"unknown API schema {api}", "nrusd:schemaTypes"))
    return problems


def check_stage(stage: Usd.Stage, file: str | None = None) -> list[Problem]:
    """Every problem found on ``stage``, validators first."""
    file = file or stage.GetRootLayer().identifier
    problems = _validator_problems(stage, file) + _metadata_problems(stage, file)
    for prim in stage.Traverse(Usd.TraverseInstanceProxies(Usd.PrimAllPrimsPredicate)):
        problems += _schema_problems(prim, file) + _count_problems(prim, file)
    return problems


def check_file(path: str | Path) -> list[Problem]:
    """Open ``path`` and check it; an unreadable file is one error."""
    try:
        stage = open_stage(path)
    except LayerContentError as error:
        return [Problem(ERROR, str(path), "/", str(error).split(": ", 1)[-1], "nrusd:readable")]
    return check_stage(stage, str(path))
