//! VMC output: `<prefix>/pose` frames as the VMC protocol (OSC over UDP) that avatar apps read —
//! VSeeFace, VMC4B in Blender, EVMC4U in Unity.
//!
//! Conversion (documented in exporter/README.md, "VMC"): our frames are w-first quaternions in the
//! right-handed body frame x forward, y left, z up (after T-pose calibration every segment is the
//! identity in the T-pose). Unity is left-handed, x right, y up, z forward, so a position
//! `(x, y, z)` becomes `(−y, z, x)` and a rotation `(w, x, y, z)` becomes Unity's `(x, y, z, w)` =
//! `(y, −z, −x, w)` (the mirror `M` has det −1, so the quaternion's vector part is `−M·v`).
//! Bones are Unity `HumanBodyBones` names mapped from the body model's segment names
//! ([`unity_bone`]); each bone's local rotation is its world rotation relative to the nearest mapped
//! Unity ancestor (for the built-in body: exactly the frame's relative rotation), and the Unity bones
//! in between that the body has no sensor for (Chest, UpperChest, the shoulders) are sent as the
//! identity.
//!
//! Every tick of `--rate` sends the newest frame as OSC bundles of at most [`MAX_DATAGRAM`] bytes:
//! `/VMC/Ext/Root/Pos`, one `/VMC/Ext/Bone/Pos` per bone, `/VMC/Ext/OK 1`, `/VMC/Ext/T`. Before the
//! first frame only `/VMC/Ext/OK 0` and `/VMC/Ext/T` go out. A receiver that is not there (UDP
//! errors such as ECONNREFUSED) is logged at most every 5 s and never stops the sender.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mocap_body::rotation::{from_wxyz, Rot};
use mocap_body::Body;
use mocap_wire::{decode, PoseFrame};
use nalgebra::Vector3;
use tokio_util::sync::CancellationToken;

/// Largest UDP datagram sent: below a 1500-byte Ethernet MTU, so Wi-Fi never fragments a bundle.
pub const MAX_DATAGRAM: usize = 1400;

/// The Unity humanoid bone a body segment drives (`None`: the segment has no Unity bone).
pub fn unity_bone(segment: &str) -> Option<&'static str> {
    Some(match segment {
        "pelvis" | "hips" => "Hips",
        "spine" | "abdomen" => "Spine",
        "chest" => "Spine",
        "upper_chest" => "UpperChest",
        "neck" => "Neck",
        "head" => "Head",
        "left_shoulder" => "LeftShoulder",
        "right_shoulder" => "RightShoulder",
        "left_upper_arm" => "LeftUpperArm",
        "right_upper_arm" => "RightUpperArm",
        "left_forearm" | "left_lower_arm" => "LeftLowerArm",
        "right_forearm" | "right_lower_arm" => "RightLowerArm",
        "left_hand" => "LeftHand",
        "right_hand" => "RightHand",
        "left_thigh" | "left_upper_leg" => "LeftUpperLeg",
        "right_thigh" | "right_upper_leg" => "RightUpperLeg",
        "left_shank" | "left_lower_leg" => "LeftLowerLeg",
        "right_shank" | "right_lower_leg" => "RightLowerLeg",
        "left_foot" => "LeftFoot",
        "right_foot" => "RightFoot",
        "left_toes" => "LeftToes",
        "right_toes" => "RightToes",
        _ => return None,
    })
}

/// The parent of a Unity humanoid bone (the standard hierarchy; `Hips` is the root).
pub fn unity_parent(bone: &str) -> Option<&'static str> {
    Some(match bone {
        "Spine" | "LeftUpperLeg" | "RightUpperLeg" => "Hips",
        "Chest" => "Spine",
        "UpperChest" => "Chest",
        "Neck" | "LeftShoulder" | "RightShoulder" => "UpperChest",
        "Head" => "Neck",
        "LeftUpperArm" => "LeftShoulder",
        "RightUpperArm" => "RightShoulder",
        "LeftLowerArm" => "LeftUpperArm",
        "RightLowerArm" => "RightUpperArm",
        "LeftHand" => "LeftLowerArm",
        "RightHand" => "RightLowerArm",
        "LeftLowerLeg" => "LeftUpperLeg",
        "RightLowerLeg" => "RightUpperLeg",
        "LeftFoot" => "LeftLowerLeg",
        "RightFoot" => "RightLowerLeg",
        "LeftToes" => "LeftFoot",
        "RightToes" => "RightFoot",
        _ => return None,
    })
}

/// Our body frame → Unity: a position.
pub fn to_unity_pos(p: &Vector3<f64>) -> [f64; 3] {
    [-p.y, p.z, p.x]
}

/// Our body frame → Unity: a rotation, as Unity's `(x, y, z, w)`.
pub fn to_unity_rot(q: &Rot) -> [f64; 4] {
    [q.j, -q.k, -q.i, q.w]
}

/// One bone of a VMC frame: Unity humanoid name, local position (m), local rotation `(x, y, z, w)`.
pub type VmcBone = (&'static str, [f64; 3], [f64; 4]);

/// One mapped node.
#[derive(Debug, Clone)]
struct Mapped {
    node: usize,
    bone: &'static str,
    /// The nearest Unity ancestor bone that is mapped (its index in `BoneMap::mapped`).
    ancestor: Option<usize>,
}

/// How a body's nodes become Unity bones.
#[derive(Debug, Clone)]
pub struct BoneMap {
    body: Body,
    mapped: Vec<Mapped>,
    /// Unity bones sent as the identity (between mapped bones), at their parent's joint.
    fillers: Vec<&'static str>,
    /// Node id → index in the body.
    index: BTreeMap<String, usize>,
    /// Joint positions in the T-pose (body frame, relative to the anchor's joint).
    joints: Vec<Vector3<f64>>,
    /// The hips' height above the lowest segment end (so the feet touch y = 0).
    hip_height: f64,
    /// Body nodes without a Unity bone (reported once).
    pub unmapped: Vec<String>,
}

impl BoneMap {
    pub fn new(body: &Body) -> anyhow::Result<BoneMap> {
        let nodes = body.nodes();
        let mut by_bone: BTreeMap<&'static str, usize> = BTreeMap::new();
        let mut unmapped = Vec::new();
        for (i, n) in nodes.iter().enumerate() {
            match unity_bone(&n.segment) {
                Some(b) if by_bone.contains_key(b) => {
                    anyhow::bail!("body {:?}: nodes {} and {} both map to the Unity bone {b}", body.name, nodes[by_bone[b]].id, n.id)
                }
                Some(b) => {
                    by_bone.insert(b, i);
                }
                None => unmapped.push(format!("{} ({})", n.id, n.segment)),
            }
        }
        anyhow::ensure!(by_bone.contains_key("Hips"), "body {:?}: no node on the pelvis/hips (the VMC root bone)", body.name);
        let order: Vec<(&'static str, usize)> =
            nodes.iter().enumerate().filter_map(|(i, n)| unity_bone(&n.segment).map(|b| (b, i))).collect();
        let mut mapped: Vec<Mapped> = Vec::new();
        let mut fillers = Vec::new();
        for (b, i) in &order {
            let mut up = unity_parent(b);
            let mut ancestor = None;
            while let Some(p) = up {
                if let Some(&j) = by_bone.get(p) {
                    ancestor = order.iter().position(|(_, k)| *k == j);
                    break;
                }
                if !fillers.contains(&p) {
                    fillers.push(p);
                }
                up = unity_parent(p);
            }
            mapped.push(Mapped { node: *i, bone: b, ancestor });
        }
        let mut joints = vec![Vector3::zeros(); nodes.len()];
        for (i, n) in nodes.iter().enumerate() {
            joints[i] = body.parent_index(i).map(|p| joints[p]).unwrap_or_else(Vector3::zeros) + Vector3::from(n.offset);
        }
        let lowest = nodes
            .iter()
            .enumerate()
            .map(|(i, n)| (joints[i] + Vector3::from(n.direction) * n.length).z.min(joints[i].z))
            .fold(0.0f64, f64::min);
        let index = nodes.iter().enumerate().map(|(i, n)| (n.id.clone(), i)).collect();
        Ok(BoneMap { body: body.clone(), mapped, fillers, index, joints, hip_height: -lowest, unmapped })
    }

    /// `(bone, node id)` of every mapped node, in body order.
    pub fn bones(&self) -> Vec<(&'static str, String)> {
        self.mapped.iter().map(|m| (m.bone, self.body.nodes()[m.node].id.clone())).collect()
    }

    /// The Unity bones sent as the identity.
    pub fn fillers(&self) -> &[&'static str] {
        &self.fillers
    }

    /// The bones of one frame: `(name, Unity position, Unity rotation x y z w)`. Nodes missing from
    /// the frame count as the identity.
    pub fn pose(&self, frame: &PoseFrame) -> Vec<VmcBone> {
        let n = self.body.nodes().len();
        let mut rel = vec![Rot::identity(); n];
        for j in &frame.joints {
            if let (Some(&i), Some(q)) = (self.index.get(&j.node), from_wxyz(j.q)) {
                rel[i] = q;
            }
        }
        let mut world = vec![Rot::identity(); n];
        for i in 0..n {
            world[i] = match self.body.parent_index(i) {
                Some(p) => world[p] * rel[i],
                None => rel[i],
            };
        }
        let mut out = Vec::with_capacity(self.mapped.len() + self.fillers.len());
        for m in &self.mapped {
            let (q, p) = match m.ancestor {
                Some(a) => {
                    let an = self.mapped[a].node;
                    (world[an].inverse() * world[m.node], self.joints[m.node] - self.joints[an])
                }
                None => (world[m.node], Vector3::new(0.0, 0.0, self.hip_height)),
            };
            out.push((m.bone, to_unity_pos(&p), to_unity_rot(&q)));
        }
        for f in &self.fillers {
            out.push((*f, [0.0; 3], [0.0, 0.0, 0.0, 1.0]));
        }
        out
    }
}

/// OSC 1.0 encoding, the part VMC uses.
pub mod osc {
    /// An argument.
    #[derive(Debug, Clone, PartialEq)]
    pub enum Arg {
        Int(i32),
        Float(f32),
        Str(String),
    }

    fn pad_str(out: &mut Vec<u8>, s: &str) {
        out.extend_from_slice(s.as_bytes());
        let n = 4 - s.len() % 4;
        out.extend(std::iter::repeat_n(0u8, n));
    }

    /// One message: address, type tags, big-endian arguments, each padded to 4 bytes.
    pub fn message(address: &str, args: &[Arg]) -> Vec<u8> {
        let mut out = Vec::with_capacity(64);
        pad_str(&mut out, address);
        let tags: String = std::iter::once(',')
            .chain(args.iter().map(|a| match a {
                Arg::Int(_) => 'i',
                Arg::Float(_) => 'f',
                Arg::Str(_) => 's',
            }))
            .collect();
        pad_str(&mut out, &tags);
        for a in args {
            match a {
                Arg::Int(v) => out.extend_from_slice(&v.to_be_bytes()),
                Arg::Float(v) => out.extend_from_slice(&v.to_be_bytes()),
                Arg::Str(s) => pad_str(&mut out, s),
            }
        }
        out
    }

    /// Bundles of messages ("immediately" time tag), each at most `max` bytes.
    pub fn bundles(messages: &[Vec<u8>], max: usize) -> Vec<Vec<u8>> {
        let head = |b: &mut Vec<u8>| {
            b.extend_from_slice(b"#bundle\0");
            b.extend_from_slice(&1u64.to_be_bytes());
        };
        let mut out = Vec::new();
        let mut cur = Vec::new();
        head(&mut cur);
        for m in messages {
            if cur.len() > 16 && cur.len() + 4 + m.len() > max {
                out.push(std::mem::take(&mut cur));
                head(&mut cur);
            }
            cur.extend_from_slice(&(m.len() as i32).to_be_bytes());
            cur.extend_from_slice(m);
        }
        if cur.len() > 16 {
            out.push(cur);
        }
        out
    }
}

/// The OSC messages of one tick.
pub fn messages(pose: Option<&[VmcBone]>, t_s: f64) -> Vec<Vec<u8>> {
    use osc::{message, Arg};
    let f = |v: f64| Arg::Float(v as f32);
    let mut out = Vec::new();
    if let Some(bones) = pose {
        out.push(message("/VMC/Ext/Root/Pos", &[Arg::Str("root".into()), f(0.0), f(0.0), f(0.0), f(0.0), f(0.0), f(0.0), f(1.0)]));
        for (name, p, q) in bones {
            out.push(message(
                "/VMC/Ext/Bone/Pos",
                &[Arg::Str((*name).into()), f(p[0]), f(p[1]), f(p[2]), f(q[0]), f(q[1]), f(q[2]), f(q[3])],
            ));
        }
    }
    out.push(message("/VMC/Ext/OK", &[Arg::Int(pose.is_some() as i32)]));
    out.push(message("/VMC/Ext/T", &[Arg::Float(t_s as f32)]));
    out
}

/// `mocap-export vmc`'s settings.
#[derive(Debug, Clone)]
pub struct VmcConfig {
    /// The key to follow, `<prefix>/pose`.
    pub pose_key: String,
    pub to: SocketAddr,
    pub rate: f64,
}

/// What the sender did (for logs and tests).
#[derive(Debug, Default, Clone)]
pub struct VmcCounts {
    pub frames: u64,
    pub undecodable: u64,
    pub ticks: u64,
    pub datagrams: u64,
    pub send_errors: u64,
}

/// Follows `config.pose_key` and sends VMC until `shutdown`.
pub async fn run(config: VmcConfig, map: BoneMap, session: zenoh::Session, shutdown: CancellationToken) -> anyhow::Result<VmcCounts> {
    let latest: Arc<Mutex<(Option<PoseFrame>, VmcCounts)>> = Arc::default();
    let l = latest.clone();
    let key = config.pose_key.clone();
    let sub = session
        .declare_subscriber(config.pose_key.clone())
        .callback(move |s| {
            let mut g = l.lock().unwrap_or_else(|p| p.into_inner());
            match decode::<PoseFrame>(&s.payload().to_bytes()) {
                Ok(f) => {
                    g.1.frames += 1;
                    // Frames of a newer epoch replace older ones; within an epoch only newer seqs.
                    let newer = g.0.as_ref().is_none_or(|o| f.epoch != o.epoch || f.seq > o.seq);
                    if newer {
                        g.0 = Some(f);
                    }
                }
                Err(e) => {
                    g.1.undecodable += 1;
                    if g.1.undecodable == 1 || g.1.undecodable.is_power_of_two() {
                        tracing::warn!("{key}: refused payload ({}): {e} ({} so far)", e.reason(), g.1.undecodable);
                    }
                }
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribing to {}: {e}", config.pose_key))?;
    let bind: SocketAddr = if config.to.is_ipv4() { "0.0.0.0:0".parse()? } else { "[::]:0".parse()? };
    let socket = tokio::net::UdpSocket::bind(bind).await?;
    tracing::info!("VMC: {} → udp {} at {} Hz ({} bones)", config.pose_key, config.to, config.rate, map.mapped.len());
    let start = Instant::now();
    let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / config.rate));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut last_warn: Option<Instant> = None;
    let mut counts = VmcCounts::default();
    loop {
        tokio::select! {
            _ = shutdown.cancelled() => break,
            _ = tick.tick() => {}
        }
        let frame = latest.lock().unwrap_or_else(|p| p.into_inner()).0.clone();
        let pose = frame.as_ref().map(|f| map.pose(f));
        let msgs = messages(pose.as_deref(), start.elapsed().as_secs_f64());
        counts.ticks += 1;
        for b in osc::bundles(&msgs, MAX_DATAGRAM) {
            match socket.send_to(&b, config.to).await {
                Ok(_) => counts.datagrams += 1,
                Err(e) => {
                    counts.send_errors += 1;
                    if last_warn.is_none_or(|t| t.elapsed() >= Duration::from_secs(5)) {
                        tracing::warn!(
                            "VMC: sending to {}: {e} (is the receiver running? {} errors so far; still sending)",
                            config.to,
                            counts.send_errors
                        );
                        last_warn = Some(Instant::now());
                    }
                }
            }
        }
    }
    let _ = sub.undeclare().await;
    let g = latest.lock().unwrap_or_else(|p| p.into_inner());
    counts.frames = g.1.frames;
    counts.undecodable = g.1.undecodable;
    Ok(counts)
}

#[cfg(test)]
mod tests {
    use super::*;
    use mocap_body::rotation::{from_euler_zyx, EulerZyx};

    #[test]
    fn the_conversion_keeps_rotations_as_unity_sees_them() {
        // A turn to the left (about up, x forward → y left) is a turn about Unity's y taking forward
        // (+z) to the left (−x): in a left-handed frame that is a negative angle.
        let q = from_euler_zyx(EulerZyx { yaw: 90.0, pitch: 0.0, roll: 0.0 });
        let u = to_unity_rot(&q);
        let h = std::f64::consts::FRAC_1_SQRT_2;
        assert!((u[0]).abs() < 1e-12 && (u[1] + h).abs() < 1e-12 && u[2].abs() < 1e-12 && (u[3] - h).abs() < 1e-12, "{u:?}");
        // Rotating a vector then converting equals converting then rotating with Unity's matrix.
        let q = from_euler_zyx(EulerZyx { yaw: 30.0, pitch: -40.0, roll: 75.0 });
        let v = Vector3::new(0.3, -0.2, 0.9);
        let rotated = to_unity_pos(&(q * v));
        let [x, y, z, w] = to_unity_rot(&q);
        let uq = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z));
        let uv = to_unity_pos(&v);
        let again = uq * Vector3::new(uv[0], uv[1], uv[2]);
        for k in 0..3 {
            assert!((rotated[k] - again[k]).abs() < 1e-12, "{rotated:?} vs {again:?}");
        }
    }

    #[test]
    fn the_default_body_maps_to_unity_bones() {
        let map = BoneMap::new(&Body::table1()).unwrap();
        let bones: Vec<&str> = map.bones().iter().map(|b| b.0).collect();
        assert_eq!(bones.len(), 12);
        for b in ["Hips", "Spine", "Neck", "Head", "LeftUpperArm", "RightLowerArm", "LeftUpperLeg", "RightLowerLeg"] {
            assert!(bones.contains(&b), "{b}");
        }
        let mut fillers = map.fillers().to_vec();
        fillers.sort();
        assert_eq!(fillers, ["Chest", "LeftShoulder", "RightShoulder", "UpperChest"]);
        assert!(map.unmapped.is_empty());
        assert!((map.hip_height - 0.93).abs() < 1e-9, "{}", map.hip_height);
    }

    #[test]
    fn osc_bytes_are_padded_big_endian() {
        let m = osc::message("/VMC/Ext/OK", &[osc::Arg::Int(1)]);
        assert_eq!(m, b"/VMC/Ext/OK\0,i\0\0\0\0\0\x01".to_vec());
        let m = osc::message("/a", &[osc::Arg::Str("root".into()), osc::Arg::Float(1.0)]);
        assert_eq!(m, b"/a\0\0,sf\0root\0\0\0\0\x3f\x80\0\0".to_vec());
        let msgs: Vec<Vec<u8>> = (0..100).map(|_| m.clone()).collect();
        let b = osc::bundles(&msgs, 300);
        assert!(b.iter().all(|x| x.len() <= 300 && x.starts_with(b"#bundle\0")));
        let total: usize = b.iter().map(|x| (x.len() - 16) / (4 + m.len())).sum();
        assert_eq!(total, 100);
    }
}
