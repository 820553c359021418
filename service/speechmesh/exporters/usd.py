"""USD (usda text, usdc binary, usdz package): the template as a UsdGeomMesh whose points are sampled per frame.

Time code i is frame i (timeCodesPerSecond = framesPerSecond = fps); startTimeCode is 0 and endTimeCode is
duration × fps − 1, which is T − 1 when the frames cover the audio: each frame shows for 1/fps, so playing
start..end inclusive lasts exactly the audio. upAxis and metersPerUnit come from the template.

Weight space adds a UsdSkel rig of the same face: a SkelRoot with a one-joint Skeleton, one BlendShape per
channel (sparse offsets + pointIndices), bound through UsdSkelBindingAPI, and a SkelAnimation whose
blendShapeWeights are sampled per frame. A skel-aware reader would apply those blendshapes on top of whatever the
points hold, so the two live in the variants "points" and "blendShapes" of one variant set, ``deformation``, on
the default prim: ``points`` (the default unless content is ``weights``) plays in any USD reader; ``blendShapes``
gives a rig to edit in a DCC.
"""

from __future__ import annotations

import io
import struct
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from ..animation import Animation
from .base import (
    MEDIA_TYPES,
    Encoded,
    UnsupportedContentError,
    base_metadata,
    check_content,
    require_weights,
    weight_names,
    words_json,
)
from .glb import moving_rows

ROOT = "/Face"
VARIANT_SET = "deformation"
SKIN = (0.80, 0.62, 0.52)


def _space(animation: Animation, content: str) -> str:
    check_content(content)
    has_basis = animation.template.basis is not None
    if content == "weights":
        weights = require_weights(animation, "usd")
        if not has_basis or animation.template.basis.shape[0] != weights.shape[1]:
            raise UnsupportedContentError(
                f"the template {animation.template.name!r} has no blendshape basis matching the animation's "
                f"{weights.shape[1]} weight channels, so USD cannot carry a blendshape rig; ask for content 'offsets'."
            )
        return "weights"
    if content == "all" and animation.weights is not None and has_basis:
        return "weights" if animation.template.basis.shape[0] == animation.weights.shape[1] else "vertex"
    return "vertex"


def _valid_identifier(name: str, taken: set[str]) -> str:
    from pxr import Tf

    base = Tf.MakeValidIdentifier(name) or "shape"
    ident, i = base, 1
    while ident in taken:
        ident, i = f"{base}_{i}", i + 1
    taken.add(ident)
    return ident


def _topology(mesh: Any, animation: Animation, material: Any) -> None:
    from pxr import Sdf, UsdGeom, UsdShade, Vt

    tpl = animation.template
    faces = np.asarray(tpl.faces, dtype=np.int32)
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(faces.reshape(-1)))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)  # a scanned/modelled face, not a subdivision cage
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(tpl.vertices, dtype=np.float32)))
    rest = np.asarray(tpl.vertices, dtype=np.float32)
    mesh.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([rest.min(0), rest.max(0)])))
    if tpl.uvs is not None:
        st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex)
        st.Set(Vt.Vec2fArray.FromNumpy(np.asarray(tpl.uvs, dtype=np.float32)))
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)


def _material(stage: Any) -> Any:
    from pxr import Gf, Sdf, UsdShade

    material = UsdShade.Material.Define(stage, f"{ROOT}/Looks/Skin")
    shader = UsdShade.Shader.Define(stage, f"{ROOT}/Looks/Skin/PreviewSurface")
    shader.CreateIdAttr("UsdPreviewSurface")
    shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*SKIN))
    shader.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(0.6)
    shader.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(0.0)
    material.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
    return material


def _points_mesh(stage: Any, path: str, animation: Animation, material: Any) -> None:
    from pxr import Usd, UsdGeom, Vt

    mesh = UsdGeom.Mesh.Define(stage, path)
    _topology(mesh, animation, material)
    points, extent = mesh.GetPointsAttr(), mesh.GetExtentAttr()
    verts = np.asarray(animation.vertices, dtype=np.float32)
    by_axis = np.ascontiguousarray(verts.transpose(0, 2, 1))  # T × 3 × V: fast contiguous reductions
    lo, hi = by_axis.min(axis=2), by_axis.max(axis=2)
    for i in range(verts.shape[0]):
        points.Set(Vt.Vec3fArray.FromNumpy(verts[i]), Usd.TimeCode(i))
        extent.Set(Vt.Vec3fArray.FromNumpy(np.stack([lo[i], hi[i]])), Usd.TimeCode(i))


def _skel_rig(stage: Any, path: str, animation: Animation, material: Any) -> None:
    from pxr import Gf, Usd, UsdGeom, UsdSkel, Vt

    names = weight_names(animation)
    weights = np.asarray(animation.weights, dtype=np.float32)
    basis = np.asarray(animation.template.basis, dtype=np.float32)
    UsdSkel.Root.Define(stage, path)
    skel = UsdSkel.Skeleton.Define(stage, f"{path}/Skeleton")
    identity = Vt.Matrix4dArray([Gf.Matrix4d(1.0)])
    skel.CreateJointsAttr(Vt.TokenArray(["root"]))
    skel.CreateBindTransformsAttr(identity)
    skel.CreateRestTransformsAttr(identity)
    anim = UsdSkel.Animation.Define(stage, f"{path}/Skeleton/Animation")
    anim.CreateJointsAttr(Vt.TokenArray(["root"]))
    anim.CreateTranslationsAttr(Vt.Vec3fArray([Gf.Vec3f(0.0)]))
    anim.CreateRotationsAttr(Vt.QuatfArray([Gf.Quatf(1.0)]))
    anim.CreateScalesAttr(Vt.Vec3hArray([Gf.Vec3h(1.0)]))
    anim.CreateBlendShapesAttr(Vt.TokenArray(names))
    bs_weights = anim.CreateBlendShapeWeightsAttr()
    for i in range(weights.shape[0]):
        bs_weights.Set(Vt.FloatArray.FromNumpy(weights[i]), Usd.TimeCode(i))
    UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets([anim.GetPath()])

    mesh = UsdGeom.Mesh.Define(stage, f"{path}/Mesh")
    _topology(mesh, animation, material)
    binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
    binding.CreateSkeletonRel().SetTargets([skel.GetPath()])
    binding.CreateJointIndicesPrimvar(constant=True, elementSize=1).Set(Vt.IntArray([0]))
    binding.CreateJointWeightsPrimvar(constant=True, elementSize=1).Set(Vt.FloatArray([1.0]))
    binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))
    taken: set[str] = set()
    targets = []
    for name, delta in zip(names, basis, strict=True):
        shape = UsdSkel.BlendShape.Define(stage, f"{path}/Mesh/{_valid_identifier(name, taken)}")
        rows = moving_rows(delta).astype(np.int32)
        shape.CreateOffsetsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(delta[rows])))
        shape.CreatePointIndicesAttr(Vt.IntArray.FromNumpy(rows))
        targets.append(shape.GetPath())
    binding.CreateBlendShapesAttr(Vt.TokenArray(names))
    binding.CreateBlendShapeTargetsRel().SetTargets(targets)


def build_stage(animation: Animation, content: str = "all") -> tuple[Any, str]:
    """An in-memory stage of the animation and the space it carries ("vertex" or "weights")."""
    from pxr import Kind, Usd, UsdGeom

    space = _space(animation, content)
    tpl = animation.template
    stage = Usd.Stage.CreateInMemory("face.usda")
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if tpl.up_axis.upper() == "Z" else UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, float(tpl.meters_per_unit))
    stage.SetTimeCodesPerSecond(float(animation.fps))
    stage.SetFramesPerSecond(float(animation.fps))
    stage.SetStartTimeCode(0.0)
    stage.SetEndTimeCode(max(animation.duration * animation.fps - 1.0, 0.0))
    root = UsdGeom.Xform.Define(stage, ROOT).GetPrim()
    Usd.ModelAPI(root).SetKind(Kind.Tokens.component)
    stage.SetDefaultPrim(root)
    stage.GetRootLayer().customLayerData = {
        "speechmesh": {**base_metadata(animation), "space": space, "words": words_json(animation)}
    }
    material = _material(stage)
    if space == "vertex":
        _points_mesh(stage, f"{ROOT}/Mesh", animation, material)
        return stage, space
    vset = root.GetVariantSets().AddVariantSet(VARIANT_SET)
    for variant in ("points", "blendShapes"):
        vset.AddVariant(variant)
        vset.SetVariantSelection(variant)
        with vset.GetVariantEditContext():
            if variant == "points":
                _points_mesh(stage, f"{ROOT}/Mesh", animation, material)
            else:
                _skel_rig(stage, f"{ROOT}/Rig", animation, material)
    vset.SetVariantSelection("blendShapes" if content == "weights" else "points")
    return stage, space


def encode_usd(animation: Animation, fmt: str = "usda", content: str = "all") -> Encoded:
    stage, space = build_stage(animation, content)
    layer = stage.GetRootLayer()
    if fmt == "usda":
        data = layer.ExportToString().encode()
    else:
        with tempfile.TemporaryDirectory(prefix="speechmesh-usd-") as tmp:
            usdc = Path(tmp) / "face.usdc"
            if not layer.Export(str(usdc)):
                raise RuntimeError("usd-core could not write the usdc layer")
            data = usdc.read_bytes()
        if fmt == "usdz":
            data = usdz_package("face.usdc", data)
    meta = base_metadata(animation)
    meta.update(content=content, space=space, time_samples=animation.n_frames, end_time_code=stage.GetEndTimeCode())
    if space == "weights":
        meta.update(blendshape_names=weight_names(animation), variant_set=VARIANT_SET,
                    default_variant=stage.GetDefaultPrim().GetVariantSet(VARIANT_SET).GetVariantSelection())  # fmt: skip
    return Encoded(data, MEDIA_TYPES[fmt], fmt, meta)


def usdz_package(name: str, layer: bytes) -> bytes:
    """A one-layer usdz: an uncompressed zip whose file data starts on a 64-byte boundary (the usdz rules).

    Written here rather than by UsdUtils.CreateNewUsdzPackage, which reopens the layer to find dependencies
    (there are none) and copies it through the file system twice.
    """
    header = 30 + len(name.encode())  # local file header: fixed part + file name, then the extra field
    pad = -(header + 4) % 64
    info = zipfile.ZipInfo(name, date_time=(2000, 1, 1, 0, 0, 0))
    info.compress_type = zipfile.ZIP_STORED
    info.extra = struct.pack("<HH", 0x1986, pad) + b"\0" * pad  # padding field, as usd's own writer uses
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        zf.writestr(info, layer)
    return buf.getvalue()
