"""Settings saved in the .blend: ``scene.emc`` (:class:`EMC_PG_settings`).

The sidebar edits these; operators read them (the import operator copies them into its own
properties so it can also run from File > Import or a script with explicit arguments).

Groups (each a nested PropertyGroup, drawn by its own stage of the sidebar):

=======================  ============================================================
``scene.emc``            the capture to import (path, patterns, offsets, frames, fps)
``scene.emc.silhouette`` how silhouettes are obtained (method, threshold, chroma key)
``scene.emc.initial``    the frame-0 mesh: visual hull / template object / mesh file,
                         vertex count, hull resolution, iterations, texture size
``scene.emc.tracking``   frame range, iterations, visibility, texture classification
                         (T, radius), rigid clustering (on/off, stiffen factor)
``scene.emc.forces``     the weights alpha..zeta of Eq. (1) (the paper's defaults)
``scene.emc.export``     glTF and Alembic output paths
=======================  ============================================================

:func:`tracker_settings` and :func:`silhouette_settings` turn these into core's
:class:`~core.tracker.TrackerSettings` and :class:`~core.observations.SilhouetteSettings`, so
the sidebar's operators and the headless command line (which sets the same properties) track
with the same parameters. :func:`track_frames` resolves the frame range.
"""
from __future__ import annotations

import bpy
from bpy.props import (BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty,
                       StringProperty)

__all__ = ["EMC_PG_settings", "tracker_settings", "silhouette_settings", "track_frames",
           "volume_bounds"]


class EMC_PG_silhouette(bpy.types.PropertyGroup):
    """How each camera's silhouette is obtained (core.observations)."""

    method: EnumProperty(
        name="Method",
        description="How silhouettes are obtained for this capture",
        items=[('AUTO', "Auto", "The capture's masks when it has them, else background "
                                "subtraction against its background plates"),
               ('MASKS', "Masks", "The capture's mask images (any bit depth or alpha), "
                                  "thresholded"),
               ('CHROMA', "Chroma Key", "Green- or blue-screen keying of the footage"),
               ('BACKGROUND', "Background Plates", "Statistical background subtraction "
                                                  "(Horprasert et al.) against the capture's "
                                                  "background plates, with shadow rejection"),
               ('MEDIAN', "Median Plate", "Background subtraction against a plate estimated "
                                          "from the footage by a temporal median")],
        default='AUTO')
    threshold: FloatProperty(
        name="Mask Threshold",
        description="Masks: a pixel is foreground above this fraction of the mask's full range",
        default=0.5, min=0.0, max=1.0)
    key: EnumProperty(
        name="Screen",
        description="Chroma key: the screen colour",
        items=[('GREEN', "Green", "Green screen"), ('BLUE', "Blue", "Blue screen")],
        default='GREEN')
    key_threshold: FloatProperty(
        name="Key Threshold",
        description="Chroma key: how much the key channel must exceed the others (fraction of "
                    "the full range) for a pixel to count as screen",
        default=0.02, min=0.0, max=1.0, precision=3)
    preview_alpha: FloatProperty(
        name="Preview Opacity",
        description="Opacity of the silhouette preview drawn over the camera's background",
        default=0.5, min=0.0, max=1.0, subtype='FACTOR')


class EMC_PG_initial(bpy.types.PropertyGroup):
    """The initial elastic mesh (frame the tracking starts from)."""

    source: EnumProperty(
        name="Source",
        description="Where the initial mesh comes from",
        items=[('HULL', "Visual Hull", "Carve the visual hull of the current frame, remesh it "
                                       "to the vertex count and deform it onto the images"),
               ('TEMPLATE', "Template Object", "Fit a mesh object of this file (e.g. a scan "
                                               "of the performer) onto the current frame"),
               ('FILE', "Mesh File", "Fit a PLY or OBJ mesh (in calibration coordinates) "
                                     "onto the current frame")],
        default='HULL')
    template: PointerProperty(
        name="Template",
        description="Mesh object to fit (its evaluated shape, in world space, is converted to "
                    "the capture's calibration coordinates); it is not modified",
        type=bpy.types.Object,
        poll=lambda self, obj: obj.type == 'MESH')
    template_path: StringProperty(
        name="Mesh File",
        description="PLY or OBJ mesh to fit, in the capture's calibration coordinates",
        subtype='FILE_PATH', default="")
    vertices: IntProperty(
        name="Vertices",
        description="Vertex count of the initial mesh (the visual hull is remeshed to about "
                    "this many near-uniform edges)",
        default=5000, min=100, soft_max=50000)
    hull_resolution: IntProperty(
        name="Hull Resolution",
        description="Voxels along the visual hull's longest side (finest level)",
        default=96, min=16, soft_max=512)
    volume: PointerProperty(
        name="Capture Volume",
        description="Mesh object (a box, say) whose bounding box clips every visual hull: the "
                    "floor, or the studio's volume. Without it the volume is found from the "
                    "silhouettes, and with every camera above the performer the space under "
                    "them that the body hides in all views survives the carve",
        type=bpy.types.Object,
        poll=lambda self, obj: obj.type == 'MESH')
    hull_tolerance: IntProperty(
        name="Hull Tolerance",
        description="Cameras that may reject a voxel before it is carved away (tolerates bad "
                    "masks)",
        default=0, min=0, soft_max=4)
    iterations: IntProperty(
        name="Iterations",
        description="Maximum iterations of the intra-frame deformation (F_e, F_s, F_i) that "
                    "fits the mesh to the first frame",
        default=60, min=1, soft_max=1000)
    normal_search: FloatProperty(
        name="Normal Search",
        description="Before that deformation, search this many mean edge lengths along each "
                    "vertex's normal for the most photo-consistent point (reaches surface the "
                    "visual hull leaves an edge or more away, such as hanging sleeves); 0: the "
                    "photometric gradient alone",
        default=3.0, min=0.0, soft_max=6.0, precision=1)
    normal_search_steps: IntProperty(
        name="Search Steps",
        description="Positions tried on each side of the vertex by that search; fewer is "
                    "faster (the search is most of the first frame's time at high resolution) "
                    "and coarser",
        default=12, min=1, soft_max=24)
    photometric_every: IntProperty(
        name="Photometric Every",
        description="Evaluate the photometric force (the search included) at every this many "
                    "iterations of the first frame's deformation and reuse it in between; 1 "
                    "evaluates it at every iteration (slower, a little more accurate)",
        default=1, min=1, soft_max=4)
    texture_size: IntProperty(
        name="Texture Size",
        description="Side in texels of the texture baked from the cameras (0: no texture)",
        default=1024, min=0, soft_max=4096)


class EMC_PG_tracking(bpy.types.PropertyGroup):
    """The frame-to-frame tracking (heterogeneous deformation model)."""

    use_scene_range: BoolProperty(
        name="Scene Range",
        description="Track the scene's frame range (set from the capture at import); off: the "
                    "First and Last frames below",
        default=True)
    frame_start: IntProperty(
        name="First",
        description="First frame to track (the initial mesh's frame, or one after a tracked "
                    "frame)",
        default=0, min=0)
    frame_end: IntProperty(
        name="Last",
        description="Last frame to track (inclusive)",
        default=0, min=0)
    max_iterations: IntProperty(
        name="Iterations",
        description="Maximum deformation iterations per frame (it stops earlier at equilibrium)",
        default=25, min=1, soft_max=1000)
    visibility_scale: FloatProperty(
        name="Visibility Scale",
        description="Depth maps for the visibility test at this fraction of the image size "
                    "(smaller: faster, coarser)",
        default=0.5, min=0.05, max=1.0, subtype='FACTOR')
    flow_hull_resolution: IntProperty(
        name="Flow Hull Resolution",
        description="Voxels along the longest side of the per-frame visual hulls the motion "
                    "flow (F_d) registers onto",
        default=64, min=16, soft_max=256)
    flow_support: FloatProperty(
        name="Flow Support",
        description="Vertices inside the visual hull and farther than this many of its voxels "
                    "from its surface (inner sleeves, between the legs) move with their "
                    "neighbours in the motion flow instead of being pulled onto the hull; 0 "
                    "registers every vertex (the paper's plain registration)",
        default=0.15, min=0.0, soft_max=2.0, precision=2)
    flow_support_next: FloatProperty(
        name="Flow Support at Next Frame",
        description="Also move with their neighbours the vertices whose constant-velocity "
                    "prediction lies inside the next frame's visual hull farther than this many "
                    "of its voxels from its surface (where two parts touch, the hull bridges "
                    "them); 0 turns it off (measured in BENCHMARKS.md)",
        default=0.5, min=0.0, soft_max=2.0, precision=2)
    visibility_erode: IntProperty(
        name="Visibility Erosion",
        description="While tracking, a camera stops counting for the vertices within this "
                    "many rings of a vertex another part of the mesh hides from it, so that "
                    "photometric patches do not straddle an occluding contour where two parts "
                    "touch; 0 is the paper's visibility (measured in BENCHMARKS.md)",
        default=1, min=0, soft_max=3)
    drift_normal: BoolProperty(
        name="Drift Across Surface",
        description="F_d's dead zone takes only its pull along the surface; the pull across "
                    "it (towards the hull) acts at every distance",
        default=True)
    anchor_weight: FloatProperty(
        name="First-Frame Textures",
        description="Weight of the first frame's textures in the photometric consistency "
                    "(an extension of the paper's Eq. 3, which compares each frame with the "
                    "one before only): ties textured surface to where it was at the start, so "
                    "errors do not pile up over the frames; 0 is the paper's model",
        default=1.0, min=0.0, soft_max=4.0, precision=2)
    inertia_rotation: BoolProperty(
        name="Turning Inertia",
        description="The inertia force predicts each vertex's next position with its velocity "
                    "turned as the surface around it turned over the last frame, so a swinging "
                    "limb is predicted along its arc; off is the paper's straight-line "
                    "extrapolation (Eq. 10)",
        default=True)
    photometric_every: IntProperty(
        name="Photometric Every",
        description="Evaluate the photometric force (F_e, the costliest) at every this many "
                    "deformation iterations and after each visibility refresh, and reuse it "
                    "in between; 1 evaluates it at every iteration, as the paper does (slower, "
                    "about as accurate)",
        default=2, min=1, soft_max=4)
    photometric_move: FloatProperty(
        name="Photometric Move",
        description="At each evaluation of the photometric force, sample again only the "
                    "vertices whose texture patch moved by more than this many edge lengths "
                    "since their last sampling (or whose visibility changed), and keep the "
                    "others' force; 0 samples every vertex, as the paper does (about 5 % "
                    "slower than 0.1, with a lower texture error)",
        default=0.0, min=0.0, soft_max=0.5, precision=3)
    warm_start: BoolProperty(
        name="Start From Motion Flow",
        description="Start each frame's deformation at the motion flow's prediction instead of "
                    "the previous frame's mesh (off: the paper's loop): a costume lags less "
                    "behind the motion, but untextured limbs keep more of the flow's errors "
                    "along their surface",
        default=True)
    texture_propagation: BoolProperty(
        name="Texture Leadership",
        description="Vertices with significant texture (Eq. 13) lead their surroundings "
                    "(Eq. 14)",
        default=True)
    texture_threshold: FloatProperty(
        name="Texture Threshold T",
        description="T of Eq. (13): image-gradient strength (grey levels in 0..1 per pixel) "
                    "above which a vertex's texture is significant",
        default=0.02, min=0.0, soft_max=0.5, precision=3)
    propagation_radius: FloatProperty(
        name="Propagation Radius",
        description="Neighbourhood of Eq. (14), in mean edge lengths: how far a textured "
                    "vertex's force is propagated along the surface",
        default=3.0, min=0.0, soft_max=20.0)
    classify_motion: BoolProperty(
        name="Rigid Clustering",
        description="Cluster the motion flow into rigid parts (Sec. 2.3.1); each part moves by "
                    "one rotation and translation and its springs are stiffened",
        default=True)
    stiffen: FloatProperty(
        name="Stiffen Factor",
        description="Spring stiffness multiplier inside a rigid cluster",
        default=10.0, min=1.0, soft_max=100.0)


class EMC_PG_forces(bpy.types.PropertyGroup):
    """The weights of Eq. (1); 0 switches a force off."""

    alpha: FloatProperty(name="Photometric (alpha)", description="Weight of F_e, the "
                         "photometric-consistency force (Eq. 2, 3)", default=0.2, min=0.0, soft_max=1.0)
    beta: FloatProperty(name="Silhouette (beta)", description="Weight of F_s, the silhouette "
                        "force pulling contour generators onto the observed contours (Eq. 4, 5)",
                        default=0.15, min=0.0, soft_max=1.0)
    gamma: FloatProperty(name="Smoothness (gamma)", description="Weight of F_i, the springs "
                         "keeping the mesh smooth and evenly sampled (Eq. 6)",
                         default=0.15, min=0.0, soft_max=1.0)
    delta: FloatProperty(name="Drift (delta)", description="Weight of F_d, the motion flow "
                         "towards the next frame's visual hull (Eq. 7-9)",
                         default=0.2, min=0.0, soft_max=1.0)
    epsilon: FloatProperty(name="Inertia (epsilon)", description="Weight of F_n, the inertia "
                           "prediction from the two previous frames (Eq. 10, 11)",
                           default=0.1, min=0.0, soft_max=1.0)
    zeta: FloatProperty(name="Repulsion (zeta)", description="Weight of F_r, the repulsion "
                        "that keeps the surface from intersecting itself (Eq. 12)",
                        default=0.2, min=0.0, soft_max=1.0)


class EMC_PG_export(bpy.types.PropertyGroup):
    """Where the result is exported."""

    gltf_path: StringProperty(
        name="glTF",
        description="GLB or glTF file the tracked mesh is exported to (morph targets and "
                    "their weights animation)",
        subtype='FILE_PATH', default="//capture.glb")
    abc_path: StringProperty(
        name="Alembic",
        description="Alembic file the tracked mesh's per-frame shapes are exported to",
        subtype='FILE_PATH', default="//capture.abc")


class EMC_PG_settings(bpy.types.PropertyGroup):
    """Elastic Mesh Capture settings of one scene."""

    capture_path: StringProperty(
        name="Capture",
        description="A capture folder holding capture.json, a capture.json file, or a "
                    "calibration file (OpenCV YAML/XML, COLMAP, Middlebury *_par.txt, "
                    "transforms.json, dome listing); a calibration file also needs an "
                    "Images pattern",
        subtype="FILE_PATH", default="")
    images: StringProperty(
        name="Images",
        description="Footage pattern per camera, relative to the calibration file's folder, "
                    "with {camera} and {frame} fields and Python format specs, e.g. "
                    "images/{camera}/{frame:04d}.png or videos/{camera}.mp4. "
                    "Ignored when a capture.json is given (it names its own)",
        default="")
    masks: StringProperty(
        name="Masks",
        description="Optional silhouette pattern, like Images; shown as a second, hidden "
                    "camera background. Ignored with a capture.json",
        default="")
    camera_offset: IntProperty(
        name="Camera Offset",
        description="Added to integer camera names before they fill {camera} (dome-lkB "
                    "numbers cameras from 0 and images from 1: offset 1). Ignored with a "
                    "capture.json",
        default=0)
    mask_camera_offset: IntProperty(
        name="Mask Offset",
        description="Camera Offset for the Masks pattern (dome-lkB: 0, its masks are numbered "
                    "like its cameras). Ignored with a capture.json",
        default=0)
    frames: StringProperty(
        name="Frames",
        description="Frame range to import as A-B (inclusive); empty means the capture's "
                    "own range, or every frame found on disk",
        default="")
    fps: FloatProperty(
        name="FPS",
        description="Frame rate of the footage; 0 keeps the capture's (25 if it gives none)",
        default=0.0, min=0.0, soft_max=240.0)
    collection: PointerProperty(
        name="Capture Collection",
        description="The imported capture whose cameras Export Cameras writes when no camera "
                    "is selected (set by Import)",
        type=bpy.types.Collection)
    silhouette: PointerProperty(type=EMC_PG_silhouette, name="Silhouettes",
                                description="How silhouettes are obtained")
    initial: PointerProperty(type=EMC_PG_initial, name="Initial Mesh",
                             description="The mesh tracking starts from")
    tracking: PointerProperty(type=EMC_PG_tracking, name="Tracking",
                              description="Frame range and tracking parameters")
    forces: PointerProperty(type=EMC_PG_forces, name="Force Weights",
                            description="Weights of the six forces (Eq. 1)")
    export: PointerProperty(type=EMC_PG_export, name="Export",
                            description="Output paths")


# --------------------------------------------------------------------------- to core

def _f(x) -> float:
    """A FloatProperty value as the decimal the user typed.

    Blender stores FloatProperty in single precision (0.2 reads back as 0.20000000298...);
    the shortest decimal that rounds to the same float32 gives back 0.2, so the settings (and
    the tracker's checkpoint parameter hash) equal core's defaults and the command line's.
    """
    import numpy as np

    return float(str(np.float32(x)))


def silhouette_settings(settings):
    """``scene.emc`` -> :class:`core.observations.SilhouetteSettings`."""
    from ..core.observations import SilhouetteSettings

    s = settings.silhouette
    return SilhouetteSettings(method=s.method.lower(), threshold=_f(s.threshold),
                              key=s.key.lower(), key_threshold=_f(s.key_threshold))


def volume_bounds(obj, root=None):
    """World bounding box of ``obj`` (its 8 bound-box corners through ``matrix_world``) in the
    capture's calibration coordinates (through the capture root's inverse), as
    ``[[x0, y0, z0], [x1, y1, z1]]``."""
    import numpy as np

    M = np.array(obj.matrix_world)
    if root is not None:
        M = np.array(root.matrix_world.inverted()) @ M
    P = np.array([tuple(c) for c in obj.bound_box], dtype=np.float64) @ M[:3, :3].T + M[:3, 3]
    return [P.min(0).tolist(), P.max(0).tolist()]


def tracker_settings(settings, root=None):
    """``scene.emc`` -> :class:`core.tracker.TrackerSettings`.

    Every field the sidebar shows is copied; the rest keep core's defaults (so the UI and the
    headless command track alike when they set the same properties). ``root`` is the capture
    root (calibration coordinates) for the Capture Volume.
    """
    import dataclasses

    from ..core.forces import ForceWeights
    from ..core.tracker import TrackerSettings

    defaults = TrackerSettings()

    w, i, t = settings.forces, settings.initial, settings.tracking
    return TrackerSettings(
        weights=ForceWeights(_f(w.alpha), _f(w.beta), _f(w.gamma), _f(w.delta),
                             _f(w.epsilon), _f(w.zeta)),
        integrator=dataclasses.replace(defaults.integrator, max_iterations=int(t.max_iterations)),
        initial_integrator=dataclasses.replace(defaults.initial_integrator,
                                               max_iterations=int(i.iterations)),
        vertices=int(i.vertices), hull_resolution=int(i.hull_resolution),
        initial_search=_f(i.normal_search), initial_search_steps=int(i.normal_search_steps),
        initial_photometric_every=int(i.photometric_every),
        hull_tolerance=int(i.hull_tolerance), flow_hull_resolution=int(t.flow_hull_resolution),
        flow_support=_f(t.flow_support), flow_support_next=_f(t.flow_support_next),
        visibility_erode=int(t.visibility_erode), drift_normal=bool(t.drift_normal),
        warm_start="flow" if t.warm_start else "none", anchor_weight=_f(t.anchor_weight),
        inertia_rotation=bool(t.inertia_rotation), photometric_every=int(t.photometric_every),
        photometric_move=_f(t.photometric_move),
        hull_bounds=volume_bounds(i.volume, root) if i.volume is not None else None,
        visibility_scale=_f(t.visibility_scale), classify_motion=bool(t.classify_motion),
        stiffen=_f(t.stiffen), texture_propagation=bool(t.texture_propagation),
        texture_threshold=_f(t.texture_threshold),
        propagation_radius=_f(t.propagation_radius))


def track_frames(scene) -> tuple[int, int]:
    """The inclusive (first, last) frame range to track from ``scene.emc.tracking``."""
    t = scene.emc.tracking
    if t.use_scene_range:
        return int(scene.frame_start), int(scene.frame_end)
    return int(t.frame_start), int(t.frame_end)


classes = (EMC_PG_silhouette, EMC_PG_initial, EMC_PG_tracking, EMC_PG_forces, EMC_PG_export,
           EMC_PG_settings)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)
    bpy.types.Scene.emc = PointerProperty(type=EMC_PG_settings,
                                          description="Elastic Mesh Capture settings")


def unregister():
    del bpy.types.Scene.emc
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
