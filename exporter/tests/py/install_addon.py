"""Installs the add-on zip the way a user does and enables it: legacy add-on install on every version,
and on 4.2+ also as an extension.   python install_addon.py ADDON.zip   (or blender -b --python … -- ZIP)"""
import sys

import bpy

ARGS = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
zip_path = ARGS[0]
ok = []
bpy.ops.preferences.addon_install(filepath=zip_path, overwrite=True)
bpy.ops.preferences.addon_enable(module="mocap_live")
assert hasattr(bpy.types.Scene, "mocap_live"), "legacy add-on did not register"
assert hasattr(bpy.types, "MOCAP_PT_live")
bpy.ops.preferences.addon_disable(module="mocap_live")
assert not hasattr(bpy.types.Scene, "mocap_live")
ok.append("legacy add-on")
if bpy.app.version >= (4, 2, 0):
    bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
    assert hasattr(bpy.types.Scene, "mocap_live"), "extension did not register"
    import addon_utils
    addon_utils.disable("bl_ext.user_default.mocap_live")
    assert not hasattr(bpy.types.Scene, "mocap_live")
    ok.append("extension")
print("OK installed and enabled as: " + ", ".join(ok))
