//! `tjy launch`, `tjy node {list,run}`, `tjy schema`: launch files and the nodes they name.

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use tjy_graph::launch::{self, NodeKind, Stop};
use tjy_graph::Backend;

/// Every node kind this binary can run.
pub fn kinds() -> Vec<NodeKind> {
    let mut k = launch::test_nodes();
    k.push(tjy_drive_sim::node::kind());
    k.push(tjy_lidar_ingest::node::kind());
    k.push(tjy_lidar_ingest::ouster::kind());
    k.push(tjy_segmenter::node::kind());
    k.push(tjy_fuser::node::kind());
    k.push(tjy_reconstructor::node::kind());
    k.push(crate::bag::player_kind());
    k.push(crate::bag::recorder_kind());
    k
}

#[derive(Args, Debug)]
pub struct LaunchArgs {
    /// The launch file (`launch_configs/*.launch.yaml`).
    pub file: PathBuf,
    /// Validate only: print what would run, start nothing.
    #[arg(long)]
    pub check: bool,
    /// Print the report (or, with --check, the resolved graph) as JSON.
    #[arg(long)]
    pub json: bool,
    /// Override the file's `transport` (dds | iceoryx2 | inproc).
    #[arg(long)]
    pub transport: Option<String>,
    /// Override the file's `composition` (processes | single_process).
    #[arg(long)]
    pub composition: Option<String>,
}

#[derive(Subcommand, Debug)]
pub enum NodeCommand {
    /// The node kinds a launch file can name, with their params.
    List {
        #[arg(long)]
        json: bool,
    },
    /// Run one node in this process until Ctrl-C / SIGTERM.
    Run(NodeRunArgs),
}

#[derive(Args, Debug)]
pub struct NodeRunArgs {
    /// Node kind (see `tjy node list`).
    #[arg(required_unless_present = "from_launch")]
    pub kind: Option<String>,
    /// Node name (default: the kind).
    #[arg(long)]
    pub name: Option<String>,
    #[arg(long, default_value = "/")]
    pub namespace: String,
    /// A param: `-p rate_hz:=5.0` (values are YAML).
    #[arg(short = 'p', long = "param")]
    pub params: Vec<String>,
    /// A ROS 2 `ros__parameters` file.
    #[arg(long)]
    pub params_file: Option<PathBuf>,
    /// `--remap FROM:=TO`.
    #[arg(long)]
    pub remap: Vec<String>,
    #[arg(long, value_parser = crate::parse_backend, default_value = "dds")]
    pub transport: Backend,
    /// Run the entry `--entry` of this launch file (how `tjy launch` starts node processes).
    #[arg(long, requires = "entry", conflicts_with = "kind")]
    pub from_launch: Option<PathBuf>,
    #[arg(long)]
    pub entry: Option<String>,
}

#[derive(Args, Debug)]
pub struct SchemaArgs {
    /// Folder the schemas are written to.
    #[arg(long, default_value = "launch_configs/schema")]
    pub out: PathBuf,
    /// Compare with the files in --out instead of writing; non-zero when they differ.
    #[arg(long)]
    pub check: bool,
}

pub fn run_launch(a: LaunchArgs) -> Result<()> {
    let ks = kinds();
    // Set for this process and inherited by the node processes, which load the same file.
    if let Some(t) = &a.transport {
        std::env::set_var(launch::TRANSPORT_ENV, t);
    }
    if let Some(c) = &a.composition {
        std::env::set_var(launch::COMPOSITION_ENV, c);
    }
    let l = launch::load(&a.file, &ks)?;
    if a.check {
        let nodes: Vec<_> = l
            .nodes
            .iter()
            .map(|n| {
                serde_json::json!({"name": n.fully_qualified_name(), "node": n.kind, "respawn": n.entry.respawn,
                    "remap": n.entry.remap, "params": serde_yaml::from_value::<serde_json::Value>(
                        serde_yaml::Value::Mapping(n.params.mapping().clone())).unwrap_or_default()})
            })
            .collect();
        let v = serde_json::json!({"file": a.file.display().to_string(), "transport": l.spec.transport,
            "composition": l.spec.composition, "nodes": nodes,
            "bag_play": l.bag_play_paths.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
            "bag_record": l.bag_record_dir.as_ref().map(|p| p.display().to_string())});
        if a.json {
            println!("{}", serde_json::to_string_pretty(&v)?);
        } else {
            println!(
                "{}: {} node(s), transport {:?}, {:?}: ok",
                a.file.display(),
                l.nodes.len(),
                l.spec.transport,
                l.spec.composition
            );
        }
        return Ok(());
    }
    let exe = std::env::current_exe().context("locating the tjy binary")?;
    let stop = Stop::from_signals();
    let report = launch::run(&l, &ks, &exe, &stop);
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        for n in &report.nodes {
            eprintln!("{:<24} {:<14} starts {:<3} {}", n.name, n.kind, n.starts, n.last_exit);
        }
        if report.shutdown_s > 0.0 {
            eprintln!("shut down in {:.2}s", report.shutdown_s);
        }
    }
    if !report.ok {
        bail!("not every node ended well (see above)");
    }
    Ok(())
}

pub fn run_node(c: NodeCommand) -> Result<()> {
    match c {
        NodeCommand::List { json } => {
            let ks = kinds();
            if json {
                let v: Vec<_> = ks
                    .iter()
                    .map(|k| serde_json::json!({"node": k.name, "about": k.about, "params": k.schema()}))
                    .collect();
                println!("{}", serde_json::to_string_pretty(&v)?);
            } else {
                for k in &ks {
                    let s = serde_json::to_value(k.schema())?;
                    let params: Vec<String> = s
                        .get("properties")
                        .and_then(|p| p.as_object())
                        .map(|p| p.keys().cloned().collect())
                        .unwrap_or_default();
                    println!("{:<16} {}  [params: {}]", k.name, k.about, params.join(", "));
                }
            }
            Ok(())
        }
        NodeCommand::Run(a) => node_run(a),
    }
}

fn node_run(a: NodeRunArgs) -> Result<()> {
    let ks = kinds();
    let (resolved, ctx) = if let (Some(file), Some(entry)) = (&a.from_launch, &a.entry) {
        let l = launch::load(file, &ks)?;
        let r = l.node(entry).with_context(|| format!("{}: no node {entry}", file.display()))?.clone();
        (r, l.context())
    } else {
        let kind = a.kind.clone().unwrap_or_default();
        let name = a.name.clone().unwrap_or_else(|| kind.clone());
        let mut text = format!(
            "nodes:\n  - node: {}\n    name: {}\n    namespace: {}\n",
            yaml(&kind),
            yaml(&name),
            yaml(&a.namespace)
        );
        if let Some(pf) = &a.params_file {
            let abs = std::fs::canonicalize(pf).with_context(|| format!("params file {}", pf.display()))?;
            text += &format!("    params_file: {}\n", yaml(&abs.display().to_string()));
        }
        let mut params = BTreeMap::new();
        for p in &a.params {
            let (k, v) = p.split_once(":=").with_context(|| format!("-p {p}: expected NAME:=VALUE"))?;
            let v: serde_yaml::Value = serde_yaml::from_str(v).with_context(|| format!("-p {p}: value"))?;
            params.insert(k.to_string(), v);
        }
        text += &format!("    params: {}\n", serde_json::to_string(&params)?);
        let mut remaps = BTreeMap::new();
        for r in &a.remap {
            let (f, t) = r.split_once(":=").with_context(|| format!("--remap {r}: expected FROM:=TO"))?;
            remaps.insert(f.to_string(), t.to_string());
        }
        text += &format!("    remap: {}\n", serde_json::to_string(&remaps)?);
        let l = launch::parse(Path::new("<command line>"), &text, &ks)?;
        let ctx = tjy_graph::GraphContext::with_backend(a.transport);
        (l.nodes[0].clone(), ctx)
    };
    let kind = ks.iter().find(|k| k.name == resolved.kind).context("node kind")?;
    let stop = Stop::from_signals();
    let rep = launch::run_single_node(kind, &resolved, &ctx, &stop);
    if rep.last_exit != "ok" {
        bail!("{}: {}", rep.name, rep.last_exit);
    }
    Ok(())
}

fn yaml(s: &str) -> String {
    serde_json::to_string(s).unwrap_or_default()
}

pub fn run_schema(a: SchemaArgs) -> Result<()> {
    let schemas = launch::schemas(&kinds());
    let mut stale = Vec::new();
    for (rel, v) in &schemas {
        let path = a.out.join(rel);
        let text = serde_json::to_string_pretty(v)? + "\n";
        if a.check {
            if std::fs::read_to_string(&path).ok().as_deref() != Some(text.as_str()) {
                stale.push(path.display().to_string());
            }
        } else {
            if let Some(d) = path.parent() {
                std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
            }
            std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
        }
    }
    if !stale.is_empty() {
        bail!("schemas out of date (regenerate with `tjy schema --out {}`): {}", a.out.display(), stale.join(", "));
    }
    if !a.check {
        eprintln!("wrote {} schema(s) under {}", schemas.len(), a.out.display());
    }
    Ok(())
}
