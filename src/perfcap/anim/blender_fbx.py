"""Run by Blender's Python, not perfcap's: ``python blender_fbx.py IN.glb OUT.fbx FPS FRAMES``.

Imports a glTF perfcap wrote (a skeleton, or a mesh with morph targets) into an empty scene at the take's
rate and exports it as FBX 7.4 with the animation baked, one key per frame over frames 0 .. FRAMES - 1
(glTF time 0 is Blender's frame 0); shape keys go with it.
Standalone on purpose: Blender's environment has bpy and its own numpy, not perfcap.
"""

import sys

import bpy

src, out, fps, frames = sys.argv[1], sys.argv[2], float(sys.argv[3]), int(sys.argv[4])
bpy.ops.wm.read_factory_settings(use_empty=True)
scene = bpy.context.scene
scene.render.fps, scene.render.fps_base = round(fps), round(fps) / fps
bpy.ops.import_scene.gltf(filepath=src)
scene.frame_start, scene.frame_end = 0, frames - 1
for o in scene.objects:
    # Blender's FBX exporter writes no animation for a mesh whose only animation is its shape keys unless
    # the object itself has a key: one on its rest transform, at frame 0.
    if o.type == "MESH" and o.data.shape_keys and o.parent is None and not o.find_armature():
        o.keyframe_insert("location", frame=0)
bpy.ops.export_scene.fbx(filepath=out, bake_anim=True, bake_anim_step=1.0, bake_anim_simplify_factor=0.0,
                         add_leaf_bones=False)
print("wrote", out)
