//! The demo rig: a procedural humanoid armature with Mixamo bone names (`make_demo_rig.py`, run in
//! Blender), and the default mapping of the 12-node body onto it in both formats.

/// Builds the rig: `blender -b --python make_demo_rig.py -- OUT.blend` or `python make_demo_rig.py OUT.blend`.
pub const RIG_SCRIPT: &str = include_str!("../demo/make_demo_rig.py");
/// Native mapping (exact: axes from the rig's rest pose).
pub const NATIVE_MAPPING: &str = include_str!("../demo/demo_mapping.json");
/// The same in the thesis's link-file format (Euler channel assignment; approximate, see README).
pub const THESIS_MAPPING: &str = include_str!("../demo/demo_mapping_thesis.json");
/// Name of the armature object the script creates.
pub const ARMATURE: &str = "DemoRig";

/// Every bone of the demo rig.
pub const BONES: &[&str] = &[
    "mixamorig:Hips",
    "mixamorig:Spine",
    "mixamorig:Spine1",
    "mixamorig:Spine2",
    "mixamorig:Neck",
    "mixamorig:Head",
    "mixamorig:HeadTop_End",
    "mixamorig:LeftShoulder",
    "mixamorig:LeftArm",
    "mixamorig:LeftForeArm",
    "mixamorig:LeftHand",
    "mixamorig:RightShoulder",
    "mixamorig:RightArm",
    "mixamorig:RightForeArm",
    "mixamorig:RightHand",
    "mixamorig:LeftUpLeg",
    "mixamorig:LeftLeg",
    "mixamorig:LeftFoot",
    "mixamorig:LeftToeBase",
    "mixamorig:RightUpLeg",
    "mixamorig:RightLeg",
    "mixamorig:RightFoot",
    "mixamorig:RightToeBase",
];

/// The bone list as owned strings (for [`crate::mapping::Mapping::check_bones`]).
pub fn bones() -> Vec<String> {
    BONES.iter().map(|s| s.to_string()).collect()
}
