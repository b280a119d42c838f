"""Asset assembly for delivery: stage layers composed under one component (or assembly) prim; usdz packages.

Layout written for ``nrusd assemble ropes.usd tree.usd wind.usd -o Asset.usda``::

    /Asset               Xform, defaultPrim, kind component (or assembly),
                         assetInfo (name, version, identifier), GeomModelAPI extentsHint
      Ropes              payload @./ropes.usd@   (time-sampled layers: payloads, unloadable in usdview)
      Tree               reference @./tree.usd@  (static layers: references)
      Wind               payload @./wind.usd@
    variant set SET on /Asset: each variant holds its own children the same way

Each child is named after its layer's content (:func:`content_name`) unless
the caller names it, and composes that layer's defaultPrim. Under a component
root the children's own ``component`` kind is overridden to ``subcomponent``
(a component holds no models); under an assembly they stay components.

Asset paths that nrusd authors (the layers, and with ``flatten`` the
textures the layers use relative to themselves) are written relative to the
output, so the folder can move; paths the inputs hold as absolute (a
capture's ``sourceFile``) stay absolute.

``.usdz``: the assembled root and every layer and texture it depends on (in
every variant, found by ``UsdUtils.ComputeAllDependencies``) are gathered in
a scratch folder and packaged with ``UsdUtils.CreateNewUsdzPackage``. Files a
usdz may not hold (capture files such as ``.c3d`` named by
``nrusd:capture:sourceFile``) are left out; the package's provenance lists
them under ``leftOutOfPackage``. ``CreateNewARKitUsdzPackage`` is not used: it
flattens to one layer and so drops payloads and variant sets.
"""
from __future__ import annotations

import contextlib
import itertools
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from pxr import Kind, Sdf, Usd, UsdGeom, UsdUtils, Vt

from nrusd.errors import LayerContentError, ParameterError
from nrusd.fileio import atomic_output
from nrusd.usd.layer import USD_SUFFIXES, LayerProvenance, check_output_path, create_stage, open_stage

USDZ_SUFFIX = ".usdz"
ASSET_SUFFIXES = (*USD_SUFFIXES, USDZ_SUFFIX)
ASSET_KINDS = (str(Kind.Tokens.component), str(Kind.Tokens.assembly))
PAYLOAD_MODES = ("auto", "all", "none")
# what a usdz package may hold (the usdz spec, usdUtilsValidators:FileExtensionValidator)
PACKAGE_EXTENSIONS = frozenset({".usd", ".usda", ".usdc", ".usdz", ".png", ".jpg", ".jpeg", ".exr",
                                ".m4a", ".mp3", ".wav"})
MAX_HINT_SELECTIONS = 64  # variant combinations whose bounds make up the extents hint
_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_VARIANT_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_-]*")  # USD variant names may start with a digit and hold '-'
_VARIANT_SPEC = re.compile(r"(?P<set>[^=:]+)=(?P<variant>[^=:]+):(?P<layer>.+)")


@dataclass(frozen=True)
class AssetPart:
    """One stage layer to compose into the asset.

    ``child`` names its prim under the asset root (None: named after the
    layer's content); ``variant_set`` and ``variant`` put it in a variant.
    """

    layer: Path
    child: str | None = None
    variant_set: str | None = None
    variant: str | None = None


@dataclass(frozen=True)
class LayerSummary:
    """What assembly needs to know of one input layer (opened once, then released)."""

    path: Path
    content_name: str
    rate: float
    start: float
    end: float
    meters_per_unit: float
    up_axis: str
    is_animated: bool


@dataclass(frozen=True)
class AssembledAsset:
    """The outcome of :func:`assemble_asset`, for the command's report."""

    path: Path
    name: str
    n_payloads: int
    n_references: int
    n_flattened: int
    variant_sets: dict[str, tuple[str, ...]]
    left_out: tuple[str, ...]  # dependencies a usdz may not hold


def _check_name(name: str, what: str, pattern: re.Pattern = _IDENTIFIER) -> None:
    if not pattern.fullmatch(name):
        raise ParameterError(f"{what} {name!r} is not a valid USD name")


def parse_layer_spec(spec: str) -> AssetPart:
    """``LAYER`` or ``CHILD=LAYER`` (the child prim's name given explicitly)."""
    child, sep, layer = spec.partition("=")
    if not sep:
        return AssetPart(Path(spec))
    if not layer:
        raise ParameterError(f"layer {spec!r}: expected CHILD=LAYER")
    _check_name(child, f"child prim name in {spec!r}")
    return AssetPart(Path(layer), child=child)


def parse_variant_spec(spec: str) -> AssetPart:
    """``SET=NAME:LAYER`` or ``SET=NAME:CHILD=LAYER`` as an :class:`AssetPart` in variant NAME of set SET."""
    match = _VARIANT_SPEC.fullmatch(spec)
    if match is None:
        raise ParameterError(f"--variant {spec!r}: expected SET=NAME:LAYER (e.g. take=raw:markers.usd)")
    _check_name(match["set"], f"--variant {spec!r}: variant set")
    _check_name(match["variant"], f"--variant {spec!r}: variant", _VARIANT_NAME)
    part = parse_layer_spec(match["layer"])
    return replace(part, variant_set=match["set"], variant=match["variant"])


def _is_animated(stage: Usd.Stage) -> bool:
    """True if any layer of the stage's layer stack holds time samples or a prim uses value clips."""
    if any(layer.ListAllTimeSamples() for layer in stage.GetLayerStack(includeSessionLayers=False)):
        return True
    return any(prim.HasAuthoredMetadata("clips") for prim in stage.Traverse())


def content_name(stage: Usd.Stage) -> str:
    """The child prim name for a stage layer, after what its defaultPrim holds.

    ``/Capture`` with ``Ropes`` -> Ropes, with ``Traces`` -> Traces, with
    ``Markers`` -> Markers, with a rig's ``Tree`` -> Tree; ``/Tree`` as a
    SkelRoot -> Skeleton, with the ``shape`` variant set -> Tree, animated ->
    AnimatedTree; an ``NrWindField`` -> Wind; anything else -> the defaultPrim's name.
    """
    root = stage.GetDefaultPrim()
    if root.GetTypeName() == "NrWindField":
        return "Wind"
    if root.GetName() == "Capture":
        children = {child.GetName() for child in root.GetChildren()}
        for child in ("Ropes", "Tree", "Traces", "Markers"):  # the most derived content names the layer
            if child in children:
                return child
    if root.GetName() == "Tree":
        if root.GetTypeName() == "SkelRoot":
            return "Skeleton"
        if root.GetVariantSets().HasVariantSet("shape"):
            return "Tree"
        return "AnimatedTree" if _is_animated(stage) else "Tree"
    return root.GetName()


def summarize_layer(path: str | os.PathLike) -> LayerSummary:
    """Open ``path`` and read what assembly needs; a clear error if it is missing, not USD or has no defaultPrim."""
    path = Path(path)
    stage = open_stage(path)
    if not stage.GetDefaultPrim():
        raise LayerContentError(f"{path}: no defaultPrim to compose (every nrusd layer has one)")
    return LayerSummary(
        path=path.resolve(), content_name=content_name(stage), rate=stage.GetTimeCodesPerSecond(),
        start=stage.GetStartTimeCode(), end=stage.GetEndTimeCode(),
        meters_per_unit=UsdGeom.GetStageMetersPerUnit(stage), up_axis=str(UsdGeom.GetStageUpAxis(stage)),
        is_animated=_is_animated(stage),
    )


def _check_agreement(summaries: list[LayerSummary]) -> tuple[float, float, float]:
    """(rate, start, end) shared by the animated layers; units and up axis shared by all.

    Static layers (a grown tree) hold no time samples, so their rate and
    range do not constrain the asset; a reference would rescale their time
    codes to the asset's rate, which moves nothing.
    """
    first = summaries[0]
    for summary in summaries[1:]:
        if summary.meters_per_unit != first.meters_per_unit:
            raise LayerContentError(f"{summary.path.name} has metersPerUnit {summary.meters_per_unit:g} but "
                                    f"{first.path.name} {first.meters_per_unit:g}: assemble layers of one unit")
        if summary.up_axis != first.up_axis:
            raise LayerContentError(f"{summary.path.name} has upAxis {summary.up_axis} but {first.path.name} "
                                    f"{first.up_axis}: assemble layers of one up axis")
    animated = [s for s in summaries if s.is_animated]
    if not animated:
        return first.rate, first.start, first.end
    lead = animated[0]
    for summary in animated[1:]:
        if summary.rate != lead.rate:
            raise LayerContentError(f"{summary.path.name} runs at {summary.rate:g} time codes per second but "
                                    f"{lead.path.name} at {lead.rate:g}: assemble layers of one capture rate")
        if (summary.start, summary.end) != (lead.start, lead.end):
            raise LayerContentError(f"{summary.path.name} spans time codes {summary.start:g}-{summary.end:g} but "
                                    f"{lead.path.name} {lead.start:g}-{lead.end:g}: assemble layers of one take")
    return lead.rate, lead.start, lead.end


def _child_names(parts: list[AssetPart], summaries: list[LayerSummary]) -> list[str]:
    """Each part's child prim name; an error naming both layers when two would compose as one prim.

    One name may recur only in different variants of one set, which never compose together.
    """
    names = [part.child or summary.content_name for part, summary in zip(parts, summaries)]
    placed: dict[tuple[str | None, str | None, str], AssetPart] = {}  # (variant set, variant, name) -> part
    for part, name in zip(parts, names):
        _check_name(name, f"{part.layer}: child prim name")
        clash = next((other for (variant_set, variant, other_name), other in placed.items() if other_name == name
                      and not (variant_set is not None and variant_set == part.variant_set and variant != part.variant)),
                     None)
        if clash is not None:
            raise ParameterError(
                f"{clash.layer} and {part.layer} would both compose as {name}: give one as CHILD=LAYER "
                f"or put them in variants of one set (--variant SET=NAME:LAYER)")
        placed[(part.variant_set, part.variant, name)] = part
    return names


def _anchored(path: str) -> str:
    """A relative asset path in the explicitly anchored form ``./x`` (not searched in resolver paths)."""
    return path if path.startswith(("./", "../")) else f"./{path}"


class _AssetPaths:
    """Absolute asset paths nrusd authors, rewritten relative to the layer's folder when it is written."""

    def __init__(self) -> None:
        self.absolute: set[str] = set()

    def add(self, path: str) -> str:
        self.absolute.add(path)
        return path

    def make_relative(self, layer: Sdf.Layer, folder: Path) -> None:
        UsdUtils.ModifyAssetPaths(layer, lambda path: _anchored(os.path.relpath(path, folder))
                                  if path in self.absolute else path)

    def flatten_resolver(self):
        """For FlattenLayerStack: paths relative to their layer are anchored (and later made relative again)."""
        def resolve(source_layer: Sdf.Layer, asset_path: str) -> str:
            if not asset_path or os.path.isabs(asset_path) or source_layer.anonymous:
                return asset_path
            return self.add(str(Path(source_layer.ComputeAbsolutePath(asset_path)).resolve()))
        return resolve


def _author_child(layer: Sdf.Layer, parent: Sdf.Path, name: str, summary: LayerSummary, *, kind: str,
                  as_payload: bool, flatten: bool, paths: _AssetPaths) -> None:
    """One child prim composing (or, with ``flatten``, holding) ``summary``'s layer defaultPrim."""
    child_path = parent.AppendChild(name)
    if flatten:
        stage = Usd.Stage.Open(str(summary.path), Usd.Stage.LoadAll)
        # the layer stack flattened keeps the input's own variant sets (a tree's shapes) as Usd flatten would not
        flat = UsdUtils.FlattenLayerStack(stage, resolveAssetPathFn=paths.flatten_resolver())
        if not Sdf.CopySpec(flat, stage.GetDefaultPrim().GetPath(), layer, child_path):
            raise LayerContentError(f"{summary.path}: USD could not copy its defaultPrim into the asset")
        spec = layer.GetPrimAtPath(child_path)
    else:
        spec = Sdf.CreatePrimInLayer(layer, child_path)
        spec.specifier = Sdf.SpecifierDef
        arc = Sdf.Payload if as_payload else Sdf.Reference
        items = spec.payloadList if as_payload else spec.referenceList
        items.Prepend(arc(paths.add(str(summary.path))))
    if kind == Kind.Tokens.component:
        spec.SetInfo("kind", Kind.Tokens.subcomponent)


def _hint_union(hints: list) -> np.ndarray:
    """Element-wise union of extents hints (pairs of min/max per purpose; purposes may be trimmed)."""
    arrays = [np.asarray(hint, dtype=np.float64).reshape(-1, 2, 3) for hint in hints if hint is not None and len(hint)]
    if not arrays:
        return np.empty((0, 2, 3))
    union = np.empty((max(len(a) for a in arrays), 2, 3))
    union[:, 0], union[:, 1] = np.inf, -np.inf  # every index is set: the longest hint reaches it
    for a in arrays:
        union[: len(a), 0] = np.minimum(union[: len(a), 0], a[:, 0])
        union[: len(a), 1] = np.maximum(union[: len(a), 1], a[:, 1])
    return union


def _extents_hint(stage: Usd.Stage, root: Usd.Prim, variant_sets: dict[str, list[str]]) -> np.ndarray:
    """Bounds per purpose holding for every frame and every variant selection (up to MAX_HINT_SELECTIONS).

    A static hint that covers the whole take lets a client cull or frame the
    asset without loading it at each time.
    """
    model = UsdGeom.ModelAPI(root)
    purposes = UsdGeom.Imageable.GetOrderedPurposeTokens()
    times = [Usd.TimeCode.Default()] + [Usd.TimeCode(t) for t in np.arange(stage.GetStartTimeCode(),
                                                                             stage.GetEndTimeCode() + 1)]
    names = list(variant_sets)
    selections = itertools.islice(itertools.product(*(variant_sets[n] for n in names)), MAX_HINT_SELECTIONS)
    hints = []
    with Usd.EditContext(stage, stage.GetSessionLayer()):
        for selection in selections:
            for set_name, variant in zip(names, selection):
                root.GetVariantSet(set_name).SetVariantSelection(variant)
            cache = UsdGeom.BBoxCache(Usd.TimeCode.Default(), purposes, useExtentsHint=False)
            for time in times:
                cache.SetTime(time)
                hints.append(model.ComputeExtentsHint(cache))
    stage.GetSessionLayer().Clear()
    return _hint_union(hints)


def _export_layer(layer: Sdf.Layer, path: Path, paths: _AssetPaths) -> None:
    """Write a copy of ``layer`` with nrusd's asset paths relative to ``path`` (the original keeps composing)."""
    detached = Sdf.Layer.CreateAnonymous(path.name)
    detached.TransferContent(layer)
    paths.make_relative(detached, path.resolve().parent)
    if not detached.Export(str(path)):
        raise LayerContentError(f"{path}: USD could not write the layer")


def _build_asset_layer(layer_path: Path, parts: list[AssetPart], summaries: list[LayerSummary], names: list[str],
                       timing: tuple[float, float, float], *, name: str, kind: str, payload: str, flatten: bool,
                       identifier: str, provenance: LayerProvenance) -> tuple[int, int, dict[str, list[str]]]:
    """Author the asset's root layer at ``layer_path``; returns (payloads, references, variant sets).

    ``timing`` is the (rate, start, end) the layers agree on (:func:`_check_agreement`).
    """
    rate, start, end = timing
    first = summaries[0]
    stage = create_stage(layer_path, rate=rate, start=start, end=end, provenance=provenance, default_prim=name,
                         kind=kind, up_axis=first.up_axis, meters_per_unit=first.meters_per_unit)
    layer = stage.GetRootLayer()
    root = stage.GetDefaultPrim()
    root_path = root.GetPath()
    paths = _AssetPaths()
    variant_sets: dict[str, list[str]] = {}
    n_payloads = n_references = 0
    for part, summary, child in zip(parts, summaries, names):
        parent = root_path
        if part.variant_set is not None:
            variant_set = root.GetVariantSets().AddVariantSet(part.variant_set)
            variant_set.AddVariant(part.variant)
            chosen = variant_sets.setdefault(part.variant_set, [])
            if part.variant not in chosen:
                chosen.append(part.variant)
            variant_set.SetVariantSelection(chosen[0])  # the first variant given is the default selection
            parent = root_path.AppendVariantSelection(part.variant_set, part.variant)
        as_payload = payload == "all" or (payload == "auto" and summary.is_animated)
        _author_child(layer, parent, child, summary, kind=kind, as_payload=as_payload, flatten=flatten, paths=paths)
        n_payloads += as_payload and not flatten
        n_references += not as_payload and not flatten
    model = Usd.ModelAPI(root)
    model.SetAssetName(name)
    model.SetAssetVersion(str(layer.customLayerData["nrusd"]["version"]))
    model.SetAssetIdentifier(Sdf.AssetPath(identifier))
    hint = _extents_hint(stage, root, variant_sets)
    if len(hint):
        UsdGeom.ModelAPI.Apply(root).SetExtentsHint([tuple(corner) for corner in hint.reshape(-1, 3)])
    _export_layer(layer, layer_path, paths)
    return n_payloads, n_references, variant_sets


@contextlib.contextmanager
def _scratch_folder(beside: Path) -> Iterator[Path]:
    """A temporary folder beside the output (same file system), removed afterwards."""
    folder = Path(tempfile.mkdtemp(prefix=f".{beside.stem}.", dir=beside.parent))
    try:
        yield folder
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def _stage_package(root_layer: Path, staging: Path, left_out: list[str]) -> Path:
    """Copy ``root_layer`` and every file it depends on into ``staging``, all paths ``./``-anchored inside it.

    The root goes to the top, every dependency to its place relative to the
    folder the dependencies share. ``UsdUtils.LocalizeAsset`` is not used: in
    usd-core 26.11 it moves a dependency's own dependencies to numbered
    folders but writes their paths relative to the package root, so a
    sublayer of a referenced layer no longer resolves inside the usdz.
    Dependencies a usdz may not hold are left out (their paths cleared) and
    appended to ``left_out``.
    """
    layers, assets, unresolved = UsdUtils.ComputeAllDependencies(Sdf.AssetPath(str(root_layer)))
    if unresolved:
        raise LayerContentError(f"{root_layer.name}: cannot package, {unresolved[0]} does not resolve")
    root_key = os.path.normpath(layers[0].realPath)
    files = [os.path.normpath(layer.realPath) for layer in layers[1:]]
    files += [os.path.normpath(path) for path in assets if Path(path).suffix.lower() in PACKAGE_EXTENSIONS]
    common = os.path.commonpath([os.path.dirname(f) for f in files]) if files else str(root_layer.parent)
    target = {root_key: staging / root_layer.name}
    target.update({f: staging / os.path.relpath(f, common) for f in files})
    if len(set(target.values())) < len(target):
        raise LayerContentError(f"{root_layer.name}: a layer of that name is among the inputs; name the output otherwise")
    for layer in layers:
        destination = target[os.path.normpath(layer.realPath)]

        def localize(asset_path: str, layer=layer, destination=destination) -> str:
            if not asset_path:
                return asset_path
            resolved = os.path.normpath(layer.ComputeAbsolutePath(asset_path))
            if resolved in target:
                return _anchored(os.path.relpath(target[resolved], destination.parent))
            if Path(asset_path).suffix.lower() not in PACKAGE_EXTENSIONS:
                left_out.append(asset_path)
                return ""
            return asset_path

        copy = Sdf.Layer.CreateAnonymous(destination.name)
        copy.TransferContent(layer)
        UsdUtils.ModifyAssetPaths(copy, localize)
        destination.parent.mkdir(parents=True, exist_ok=True)
        if not copy.Export(str(destination)):
            raise LayerContentError(f"{destination}: USD could not write the layer")
    for source in files:
        if not target[source].exists():  # not a layer: a texture
            target[source].parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(source, target[source])
    if left_out:
        staged = Sdf.Layer.FindOrOpen(str(target[root_key]))
        data = dict(staged.customLayerData)
        data["nrusd"] = {**data.get("nrusd", {}), "leftOutOfPackage": Vt.StringArray(sorted(set(left_out)))}
        staged.customLayerData = data
        if not staged.Save():
            raise LayerContentError(f"{target[root_key]}: USD could not write the layer")
    return target[root_key]


def _package_usdz(root_layer: Path, output_path: Path, left_out: list[str]) -> None:
    """Gather ``root_layer`` and everything it depends on, then package it as ``output_path`` atomically."""
    staged_root = _stage_package(root_layer, root_layer.parent / "package", left_out)
    with atomic_output(output_path) as temp_path:
        temp_path.unlink()  # the packager writes a new file
        if not UsdUtils.CreateNewUsdzPackage(Sdf.AssetPath(str(staged_root)), str(temp_path)):
            raise LayerContentError(f"{output_path}: USD could not write the usdz package")


def assemble_asset(
    output_path: str | os.PathLike,
    parts: list[AssetPart],
    provenance: LayerProvenance,
    *,
    name: str | None = None,
    kind: str = Kind.Tokens.component,
    payload: str = "auto",
    flatten: bool = False,
) -> AssembledAsset:
    """Compose stage layers into one deliverable asset; returns what was written.

    Parameters
    ----------
    output_path : path-like
        ``.usda``, ``.usdc``, ``.usd`` (a root layer beside its inputs) or
        ``.usdz`` (a self-contained package).
    parts : list of AssetPart
        The layers; those with a ``variant_set`` go into that variant set of
        the root, whose default selection is the first variant given.
    provenance : LayerProvenance
        Recorded in the root layer (the layers' paths and hashes among it).
    name : str or None
        The root prim and asset name; default the output's stem made a valid identifier.
    kind : {'component', 'assembly'}
    payload : {'auto', 'all', 'none'}
        Which layers compose as payloads: ``auto`` the animated ones (they
        are the heavy ones), ``all`` or ``none``; the rest as references.
    flatten : bool
        Copy every layer's content into the one root layer (variant sets
        kept, the inputs' own too) instead of composing them.

    Nothing is written if any input is bad; the output appears whole or not at all.
    """
    output_path = check_output_path(output_path, ASSET_SUFFIXES)
    name = name if name is not None else re.sub(r"\W", "_", output_path.stem)
    if name[:1].isdigit():
        name = f"_{name}"
    _check_name(name, "asset name")
    if kind not in ASSET_KINDS:
        raise ParameterError(f"kind {kind!r} is not one of {', '.join(ASSET_KINDS)}")
    if payload not in PAYLOAD_MODES:
        raise ParameterError(f"payload {payload!r} is not one of {', '.join(PAYLOAD_MODES)}")
    if not parts:
        raise ParameterError("no layers to assemble")
    summaries = [summarize_layer(part.layer) for part in parts]
    if any(summary.path == output_path.resolve() for summary in summaries):
        raise ParameterError(f"{output_path}: the output is one of the layers to assemble")
    names = _child_names(parts, summaries)
    timing = _check_agreement(summaries)
    left_out: list[str] = []

    def build(layer_path: Path) -> tuple[int, int, dict[str, list[str]]]:
        return _build_asset_layer(layer_path, parts, summaries, names, timing, name=name, kind=kind,
                                  payload=payload, flatten=flatten, identifier=f"./{output_path.name}", provenance=provenance)

    if output_path.suffix == USDZ_SUFFIX:
        with _scratch_folder(output_path) as scratch:
            root_layer = scratch / f"{output_path.stem}.usdc"  # binary inside the package
            counts = build(root_layer)
            _package_usdz(root_layer, output_path, left_out)
    else:
        # the temporary file is beside the output, so paths relative to it stay right after the rename
        with atomic_output(output_path) as temp_path:
            counts = build(temp_path)
    n_payloads, n_references, variant_sets = counts
    return AssembledAsset(output_path, name, n_payloads, n_references, len(parts) if flatten else 0,
                          {key: tuple(value) for key, value in variant_sets.items()}, tuple(dict.fromkeys(left_out)))


__all__ = [
    "ASSET_KINDS",
    "ASSET_SUFFIXES",
    "PAYLOAD_MODES",
    "AssembledAsset",
    "AssetPart",
    "LayerSummary",
    "assemble_asset",
    "content_name",
    "parse_layer_spec",
    "parse_variant_spec",
    "summarize_layer",
]
