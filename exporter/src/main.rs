//! `mocap-export`: thin CLI over the `mocap_export` library.

use std::fs::File;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use mocap_body::Body;
use mocap_export::{addon, blender, bvh, demo, foxglove, mapping, passthrough, vmc, Mapping, Motion};

#[derive(Parser)]
#[command(name = "mocap-export", version, about = "Export processed motion to Blender, BVH, CSV, JSON or Foxglove; send live poses as VMC")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(clap::Args)]
struct BodyArgs {
    /// Body model JSON (default: the built-in 12-node body).
    #[arg(long)]
    body: Option<PathBuf>,
}

#[derive(clap::Args)]
struct BoneArgs {
    /// Check target bones against this list (one bone name per line).
    #[arg(long, conflicts_with = "demo_bones")]
    bones: Option<PathBuf>,
    /// Check target bones against the demo rig's bones.
    #[arg(long)]
    demo_bones: bool,
}

#[derive(Clone, Copy, ValueEnum)]
enum Names {
    Segments,
    Nodes,
}

#[derive(Subcommand)]
enum Cmd {
    /// Write a self-contained Python script that keyframes a rig in Blender.
    Blender {
        input: PathBuf,
        /// Mapping file: the thesis's link file or a native mapping.
        #[arg(long)]
        mapping: PathBuf,
        #[arg(short, long)]
        output: PathBuf,
        /// Frame rate r of eq. 12–13 (fn = t / (1000 / r)).
        #[arg(long, default_value_t = 60.0)]
        fps: f64,
        /// Make the script render (Workbench): a still (.png) or the animation (.mp4).
        #[arg(long)]
        render: Option<String>,
        /// Frame to render for a still (default: the first).
        #[arg(long)]
        render_frame: Option<f64>,
        /// Armature object name (default: the mapping's, else the armature with most mapped bones).
        #[arg(long)]
        armature: Option<String>,
        #[command(flatten)]
        body: BodyArgs,
        #[command(flatten)]
        bones: BoneArgs,
    },
    /// Write BVH (hierarchy from the body model, channels Zrotation Xrotation Yrotation).
    Bvh {
        input: PathBuf,
        #[arg(short, long)]
        output: PathBuf,
        /// Output frame rate (default: the input's, if uniform, else 60); resamples by SLERP.
        #[arg(long)]
        fps: Option<f64>,
        #[command(flatten)]
        body: BodyArgs,
        /// Joint names: body segment names or node ids.
        #[arg(long, value_enum, default_value = "segments")]
        joint_names: Names,
    },
    /// The input with a frame column (eq. 12–13) as CSV.
    Csv {
        input: PathBuf,
        #[arg(short, long)]
        output: PathBuf,
        #[arg(long, default_value_t = 60.0)]
        fps: f64,
    },
    /// The input with frame numbers as JSON (columnar per node).
    Json {
        input: PathBuf,
        #[arg(short, long)]
        output: PathBuf,
        #[arg(long, default_value_t = 60.0)]
        fps: f64,
    },
    /// Validate a mapping file (and its bones, with --bones or --demo-bones).
    CheckMapping {
        mapping: PathBuf,
        #[command(flatten)]
        body: BodyArgs,
        #[command(flatten)]
        bones: BoneArgs,
    },
    /// Write the demo rig builder and its default mappings into a directory.
    DemoRig {
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Build the live add-on's zip (installs on Blender 3.4 and 4.2+).
    AddonZip {
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Follow <prefix>/pose live and send VMC (OSC over UDP) to VSeeFace, VMC4B, EVMC4U, …
    Vmc {
        /// Rig whose frames to follow (default: this host's name).
        #[arg(long)]
        rig: Option<String>,
        /// Follow <PREFIX>/pose instead of mocap/<rig>/pose (a processor's --output).
        #[arg(long)]
        prefix: Option<String>,
        /// The VMC receiver (a Marionette: VSeeFace, VMC4B, EVMC4U).
        #[arg(long, default_value = "127.0.0.1:39539")]
        to: String,
        /// Bundles sent per second (the newest frame each time).
        #[arg(long, default_value_t = 60.0)]
        rate: f64,
        #[command(flatten)]
        body: BodyArgs,
        #[command(flatten)]
        zenoh: mocap_node::ZenohArgs,
    },
    /// Write an MCAP of foxglove.FrameTransforms (one frame per node) for Foxglove/Lichtblick.
    Foxglove {
        /// The processor's CSV, or a session directory (processed with `mocap-process run`'s defaults).
        input: PathBuf,
        #[arg(short, long)]
        output: PathBuf,
        #[command(flatten)]
        body: BodyArgs,
    },
}

fn load_body(a: &BodyArgs) -> Result<Body> {
    Ok(match &a.body {
        Some(p) => Body::load(p)?,
        None => Body::table1(),
    })
}

fn load_mapping(path: &Path, body: &Body, bones: &BoneArgs) -> Result<Mapping> {
    let m = Mapping::load(path, body)?;
    let origin = path.display().to_string();
    if let Some(list) = &bones.bones {
        m.check_bones(&mapping::load_bone_list(list)?, &origin)?;
    } else if bones.demo_bones {
        m.check_bones(&demo::bones(), &origin)?;
    }
    Ok(m)
}

fn create(path: &Path) -> Result<File> {
    File::create(path).with_context(|| format!("cannot create {}", path.display()))
}

fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::Blender { input, mapping, output, fps, render, render_frame, armature, body, bones } => {
            let body = load_body(&body)?;
            let map = load_mapping(&mapping, &body, &bones)?;
            let motion = Motion::load(&input)?;
            let opts = blender::BlenderOptions {
                fps,
                render,
                render_frame,
                armature,
                source: format!("{} with mapping {}", input.display(), mapping.display()),
            };
            let stats = blender::write_script(&motion, &map, &opts, create(&output)?)?;
            if !stats.unmatched_nodes.is_empty() {
                eprintln!("warning: mapped nodes without samples in {}: {:?}", input.display(), stats.unmatched_nodes);
            }
            eprintln!(
                "{}: {} bones, {} keys, frames {}..{} at {fps} fps",
                output.display(),
                stats.tracks,
                stats.keys,
                stats.frame_start,
                stats.frame_end
            );
        }
        Cmd::Bvh { input, output, fps, body, joint_names } => {
            let body = load_body(&body)?;
            let motion = Motion::load(&input)?;
            let joint_names = match joint_names {
                Names::Segments => bvh::JointNames::Segments,
                Names::Nodes => bvh::JointNames::Nodes,
            };
            let g = bvh::write_bvh(&body, &motion, &bvh::BvhOptions { fps, joint_names }, create(&output)?)?;
            eprintln!(
                "{}: {} frames, frame time {:.10} s{}",
                output.display(),
                g.t_ms.len(),
                g.frame_time,
                if g.resampled { " (resampled by SLERP)" } else { "" }
            );
        }
        Cmd::Csv { input, output, fps } => passthrough::write_csv(&Motion::load(&input)?, check_fps(fps)?, create(&output)?)?,
        Cmd::Json { input, output, fps } => passthrough::write_json(&Motion::load(&input)?, check_fps(fps)?, create(&output)?)?,
        Cmd::CheckMapping { mapping, body, bones } => {
            let body = load_body(&body)?;
            let m = load_mapping(&mapping, &body, &bones)?;
            println!(
                "{}: ok, {} format, {} entries",
                mapping.display(),
                if m.thesis { "thesis link-file" } else { "native" },
                m.entries.len()
            );
        }
        Cmd::DemoRig { output } => {
            std::fs::create_dir_all(&output).with_context(|| format!("cannot create {}", output.display()))?;
            for (name, text) in [
                ("make_demo_rig.py", demo::RIG_SCRIPT),
                ("demo_mapping.json", demo::NATIVE_MAPPING),
                ("demo_mapping_thesis.json", demo::THESIS_MAPPING),
                ("demo_bones.txt", &(demo::BONES.join("\n") + "\n")),
            ] {
                let p = output.join(name);
                std::fs::write(&p, text).with_context(|| format!("cannot write {}", p.display()))?;
            }
            eprintln!(
                "wrote {}; build the rig with: blender -b --python {}/make_demo_rig.py -- demo_rig.blend",
                output.display(),
                output.display()
            );
        }
        Cmd::AddonZip { output } => addon::write_addon_zip(create(&output)?)?,
        Cmd::Vmc { rig, prefix, to, rate, body, zenoh } => {
            let body = load_body(&body)?;
            let rig = rig.unwrap_or_else(|| mocap_wire::keys::sanitize_chunk(&mocap_node::host_name()));
            mocap_wire::keys::check_chunk("--rig", &rig).map_err(anyhow::Error::msg)?;
            let prefix = prefix.unwrap_or_else(|| mocap_wire::keys::rig_prefix(&rig));
            let to: std::net::SocketAddr = to.parse().with_context(|| format!("--to {to}: want IP:PORT, e.g. 127.0.0.1:39539"))?;
            if !(rate.is_finite() && rate > 0.0 && rate <= 1000.0) {
                bail!("--rate {rate}: must be a number of bundles per second in (0, 1000]");
            }
            let map = vmc::BoneMap::new(&body)?;
            if !map.unmapped.is_empty() {
                eprintln!("warning: body nodes without a Unity bone (not sent): {:?}", map.unmapped);
            }
            let config = vmc::VmcConfig { pose_key: mocap_wire::keys::pose_under(&prefix), to, rate };
            mocap_node::init_tracing();
            let rt = tokio::runtime::Runtime::new()?;
            rt.block_on(async {
                let shutdown = mocap_node::shutdown_token()?;
                let session = zenoh.open_until(&shutdown).await?;
                let r = vmc::run(config, map, session.clone(), shutdown).await;
                let _ = session.close().await;
                let c = r?;
                tracing::info!(
                    "VMC stopped: {} frames received ({} refused), {} bundles sent, {} send errors",
                    c.frames,
                    c.undecodable,
                    c.datagrams,
                    c.send_errors
                );
                anyhow::Ok(())
            })?;
        }
        Cmd::Foxglove { input, output, body } => {
            let body = load_body(&body)?;
            let motion = if input.is_dir() { foxglove::process_session(&input, &body)? } else { Motion::load(&input)? };
            let f = std::io::BufWriter::new(create(&output)?);
            let s = foxglove::write_mcap(&motion, &body, f).with_context(|| format!("writing {}", output.display()))?;
            if !s.unknown_nodes.is_empty() {
                eprintln!("warning: nodes not in the body model (placed at their parent's origin): {:?}", s.unknown_nodes);
            }
            eprintln!("{}: {} messages, {} transforms on {}", output.display(), s.messages, s.transforms, foxglove::TOPIC);
        }
    }
    Ok(())
}

fn check_fps(fps: f64) -> Result<f64> {
    if !(fps.is_finite() && fps > 0.0) {
        bail!("--fps must be a positive number, got {fps}");
    }
    Ok(fps)
}

fn main() {
    if let Err(e) = run(Cli::parse()) {
        eprintln!("mocap-export: error: {e:#}");
        std::process::exit(1);
    }
}
