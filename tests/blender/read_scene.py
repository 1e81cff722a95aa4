"""Run by Blender's Python (``.venv-blender/bin/python read_scene.py FILE FPS FRAMES...``): import FILE the
way an animator does (glTF, BVH, USD or FBX importer, chosen by suffix) into an empty scene at FPS, and
print as JSON what Blender reads: the scene's rate; for an armature its bone names, its action's frame
range and each bone's head in world space (m, Blender's Z up) at each of FRAMES; for a mesh with shape
keys their names and values at each of FRAMES."""

import json
import sys

import bpy

path, fps, frames = sys.argv[1], float(sys.argv[2]), [int(f) for f in sys.argv[3:]]
bpy.ops.wm.read_factory_settings(use_empty=True)
scene = bpy.context.scene
scene.render.fps, scene.render.fps_base = round(fps), round(fps) / fps
low = path.lower()
if low.endswith((".glb", ".gltf")):
    bpy.ops.import_scene.gltf(filepath=path)
elif low.endswith(".bvh"):
    bpy.ops.import_anim.bvh(filepath=path, update_scene_fps=True, update_scene_duration=True, global_scale=0.01)
elif low.endswith((".usd", ".usda", ".usdc")):
    bpy.ops.wm.usd_import(filepath=path)
elif low.endswith(".fbx"):
    bpy.ops.import_scene.fbx(filepath=path, anim_offset=0.0)  # FBX time 0 on frame 0 (the importer defaults to 1)
out = {"fps": scene.render.fps / scene.render.fps_base, "heads": {}, "shape_keys": {}}
arm = next((o for o in scene.objects if o.type == "ARMATURE"), None)
if arm is not None:
    act = arm.animation_data.action if arm.animation_data else None
    out.update(bones=[b.name for b in arm.data.bones], action_range=list(act.frame_range) if act else None)
keyed = next((o for o in scene.objects if o.type == "MESH" and o.data.shape_keys), None)
if keyed is not None:
    out["shape_key_names"] = [k.name for k in keyed.data.shape_keys.key_blocks[1:]]  # [0] is the basis
for f in frames:
    scene.frame_set(f)
    if arm is not None:
        out["heads"][f] = {b.name: list(arm.matrix_world @ b.head) for b in arm.pose.bones}
    if keyed is not None:
        out["shape_keys"][f] = {k.name: k.value for k in keyed.data.shape_keys.key_blocks[1:]}
print("JSON" + json.dumps(out))
