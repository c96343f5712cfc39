//! Launch-file validation: every error names the file, the line and the key.

use super::*;

fn kinds() -> Vec<NodeKind> {
    test_nodes()
}

fn err(text: &str) -> LaunchError {
    match parse(Path::new("t/graph.launch.yaml"), text, &kinds()) {
        Ok(_) => panic!("accepted:\n{text}"),
        Err(e) => e,
    }
}

const GOOD: &str = "\
transport: iceoryx2
nodes:
  - node: test_talker
    name: talker
    params: { rate_hz: 50.0, topic: chatter }
    respawn: true
  - node: test_listener
    name: listener
    namespace: /ns
    remap: { /ns/chatter: /chatter }
";

#[test]
fn a_good_file_loads_with_params_and_remaps() {
    let l = parse(Path::new("g.launch.yaml"), GOOD, &kinds()).expect("valid");
    assert_eq!(l.spec.transport, Transport::Iceoryx2);
    assert_eq!(l.nodes.len(), 2);
    assert_eq!(l.nodes[0].params.get::<f64>("n", "rate_hz").unwrap(), Some(50.0));
    assert_eq!(l.nodes[1].fully_qualified_name(), "/ns/listener");
    assert!(l.node("/ns/listener").is_some());
    assert!(l.nodes[0].entry.respawn);
}

#[test]
fn unknown_node_names_line_and_key() {
    let e = err("nodes:\n  - node: test_talker\n    name: a\n  - node: lidar_ingestt\n    name: b\n");
    assert_eq!((e.line, e.key.as_str()), (Some(4), "nodes[1].node"), "{e}");
    assert!(e.to_string().starts_with("t/graph.launch.yaml:4: nodes[1].node: unknown node 'lidar_ingestt'"), "{e}");
    assert!(e.what.contains("test_talker"), "lists the known nodes: {e}");
}

#[test]
fn unknown_param_names_the_param_line() {
    let e = err("nodes:\n  - node: test_talker\n    name: a\n    params:\n      rate_hz: 3\n      rate_hzz: 4\n");
    assert_eq!((e.line, e.key.as_str()), (Some(6), "nodes[0].params.rate_hzz"), "{e}");
    assert!(e.what.contains("unknown field `rate_hzz`"), "{e}");
}

#[test]
fn wrong_param_type_names_the_param_line() {
    let e = err("nodes:\n  - node: test_talker\n    name: a\n    params:\n      points: many\n");
    assert_eq!((e.line, e.key.as_str()), (Some(5), "nodes[0].params.points"), "{e}");
    assert!(e.what.contains("invalid type"), "{e}");
}

#[test]
fn duplicate_names_are_rejected() {
    let e = err("nodes:\n  - node: test_talker\n    name: a\n  - node: test_listener\n    name: a\n");
    assert_eq!((e.line, e.key.as_str()), (Some(5), "nodes[1].name"), "{e}");
    assert!(e.what.contains("duplicate node name /a"), "{e}");
    // The same name in another namespace is another node.
    parse(
        Path::new("x"),
        "nodes:\n  - node: test_talker\n    name: a\n  - node: test_listener\n    name: a\n    namespace: /b\n",
        &kinds(),
    )
    .expect("distinct namespaces");
}

#[test]
fn unknown_transport_and_unknown_keys() {
    let e = err("transport: zenoh\nnodes: []\n");
    assert_eq!((e.line, e.key.as_str()), (Some(1), "transport"), "{e}");
    assert!(e.what.contains("unknown variant `zenoh`") && e.what.contains("iceoryx2"), "{e}");
    let e = err("nodes:\n  - node: test_talker\n    name: a\n    respwan: true\n");
    assert_eq!((e.line, e.key.as_str()), (Some(4), "nodes[0].respwan"), "{e}");
    let e = err("nodes:\n  - node: test_talker\n    name: a\n    respawn: often\n");
    assert_eq!((e.line, e.key.as_str()), (Some(4), "nodes[0].respawn"), "{e}");
    let e = err("nodes:\n  - node: test_talker\n");
    assert!(e.what.contains("missing field `name`") && e.line == Some(2), "{e}");
}

#[test]
fn missing_bag_and_params_file() {
    let e = err("transport: dds\nbag_play:\n  path: no/such/bag\nnodes: []\n");
    assert_eq!((e.line, e.key.as_str()), (Some(3), "bag_play.path"), "{e}");
    assert!(e.what.contains("no/such/bag does not exist"), "{e}");
    let e = err("nodes:\n  - node: test_talker\n    name: a\n    params_file: nope.yaml\n");
    assert_eq!((e.line, e.key.as_str()), (Some(4), "nodes[0].params_file"), "{e}");
}

#[test]
fn params_file_errors_name_the_params_file_line() {
    let dir = std::env::temp_dir().join(format!("tjy_launch_pf_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("p.yaml"), "/**:\n  ros__parameters:\n    rate_hz: 5.0\n    pointz: 3\n").unwrap();
    let f = dir.join("g.launch.yaml");
    let text = "nodes:\n  - node: test_talker\n    name: a\n    params_file: p.yaml\n";
    let e = parse(&f, text, &kinds()).unwrap_err();
    assert!(e.file.ends_with("p.yaml") && e.line == Some(4) && e.key.contains("pointz"), "{e}");
    std::fs::write(dir.join("p.yaml"), "/**:\n  ros__parameters:\n    rate_hz: 5.0\n").unwrap();
    let l = parse(&f, &format!("{text}    params: {{ points: 7 }}\n"), &kinds()).expect("valid");
    assert_eq!(l.nodes[0].params.get::<f64>("a", "rate_hz").unwrap(), Some(5.0));
    assert_eq!(l.nodes[0].params.get::<u32>("a", "points").unwrap(), Some(7));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn inproc_needs_one_process() {
    let e = err("transport: inproc\nnodes:\n  - node: test_talker\n    name: a\n");
    assert_eq!((e.line, e.key.as_str()), (Some(1), "transport"), "{e}");
    parse(
        Path::new("x"),
        "transport: inproc\ncomposition: single_process\nnodes:\n  - node: test_talker\n    name: a\n",
        &kinds(),
    )
    .expect("single process inproc");
    let e = err("topic_transport:\n  /x: inproc\nnodes:\n  - node: test_talker\n    name: a\n");
    assert_eq!((e.line, e.key.as_str()), (Some(2), "topic_transport./x"), "{e}");
}

#[test]
fn bad_names_and_remaps() {
    let e = err("nodes:\n  - node: test_talker\n    name: my-node\n");
    assert_eq!((e.line, e.key.as_str()), (Some(3), "nodes[0].name"), "{e}");
    let e = err("nodes:\n  - node: test_talker\n    name: a\n    remap: { chatter: 'bad name' }\n");
    assert_eq!(e.key, "nodes[0].remap.chatter", "{e}");
    let e = err("nodes:\n  - node: test_talker\n    name: a\n    namespace: ns\n");
    assert_eq!(e.key, "nodes[0].namespace", "{e}");
}

#[test]
fn syntax_errors_have_a_line() {
    let e = err("nodes:\n  - node: test_talker\n    name: [a\n");
    assert!(e.line.is_some(), "{e}");
}

#[test]
fn schema_types_node_params() {
    let s = schemas(&kinds());
    let launch = &s["launch.schema.json"];
    let variants = launch.pointer("/properties/nodes/items/oneOf").and_then(|v| v.as_array()).expect("oneOf");
    assert_eq!(variants.len(), 2);
    assert_eq!(variants[0].pointer("/properties/node/const").and_then(|v| v.as_str()), Some("test_talker"));
    assert!(variants[0].pointer("/properties/params/properties/rate_hz").is_some(), "{}", variants[0]);
    assert!(s.contains_key("params/test_listener.schema.json"));
}

#[test]
fn bag_play_takes_one_bag_or_a_list() {
    let bags = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../bags");
    let (drive, uav) = (bags.join("demo_drive"), bags.join("demo_uav_cloud"));
    let one = format!("transport: dds\nbag_play: {{ path: {} }}\nnodes: []\n", drive.display());
    let l = parse(Path::new("g.launch.yaml"), &one, &kinds()).expect("one bag");
    assert_eq!(l.bag_play_paths, vec![drive.clone()]);
    let two = format!(
        "transport: dds\nbag_play:\n  - {{ path: {} }}\n  - {{ path: {}, rate: 2.0 }}\nnodes: []\n",
        drive.display(),
        uav.display()
    );
    let l = parse(Path::new("g.launch.yaml"), &two, &kinds()).expect("two bags");
    assert_eq!(l.bag_play_paths, vec![drive.clone(), uav]);
    assert_eq!(l.spec.bag_play.as_ref().map(|b| b.list()[1].rate), Some(2.0));
    let e = err(&format!(
        "transport: dds\nbag_play:\n  - {{ path: {} }}\n  - {{ path: no/such/bag }}\nnodes: []\n",
        drive.display()
    ));
    assert!(e.key == "bag_play.path" && e.what.contains("no/such/bag does not exist"), "{e}");
    let e = err("transport: dds\nbag_play: []\nnodes: []\n");
    assert!(e.key == "bag_play" && e.what.contains("empty list"), "{e}");
    // Players linger by default; how long they wait for subscribers is checked.
    assert!(l.bag_plays().iter().all(|p| p.linger && p.wait_s.is_none() && p.expect.is_empty()));
    let e = err(&format!("transport: dds\nbag_play: {{ path: {}, wait_s: -1 }}\nnodes: []\n", drive.display()));
    assert_eq!(e.key, "bag_play.wait_s", "{e}");
    let e =
        err(&format!("transport: dds\nready_timeout_s: .nan\nbag_play: {{ path: {} }}\nnodes: []\n", drive.display()));
    assert_eq!(e.key, "ready_timeout_s", "{e}");
}

#[test]
fn a_node_with_on_exit_shutdown_ends_the_graph() {
    let text = "\
transport: inproc
composition: single_process
nodes:
  - node: test_talker
    name: talker
    params: { rate_hz: 100.0, topic: chatter, count: 5 }
    on_exit: shutdown
  - node: test_listener
    name: listener
    params: { topic: chatter }
";
    let l = parse(Path::new("g.launch.yaml"), text, &kinds()).expect("valid");
    assert_eq!(l.nodes[0].entry.on_exit, OnExit::Shutdown);
    assert_eq!(l.nodes[1].entry.on_exit, OnExit::Continue);
    let stop = Stop::new();
    let t0 = std::time::Instant::now();
    let report = run(&l, &kinds(), Path::new("/nonexistent/tjy"), &stop);
    // The listener alone would run forever: the talker's exit stopped it.
    assert!(stop.is_stopped() && t0.elapsed().as_secs_f64() < 20.0, "{report:?}");
    assert!(report.ok, "{report:?}");
    assert!(report.nodes.iter().all(|n| n.last_exit == "ok" && !n.killed_at_shutdown), "{report:?}");
    let e = err("nodes:\n  - node: test_talker\n    name: a\n    on_exit: explode\n");
    assert!(e.key.contains("on_exit") && e.what.contains("unknown variant"), "{e}");
}

#[test]
fn cpu_dma_latency_is_optional_and_checked() {
    let l = parse(Path::new("g.launch.yaml"), GOOD, &kinds()).expect("valid");
    assert_eq!(l.spec.cpu_dma_latency_us, None);
    let text = format!("cpu_dma_latency_us: 0\n{GOOD}");
    let l = parse(Path::new("g.launch.yaml"), &text, &kinds()).expect("valid");
    assert_eq!(l.spec.cpu_dma_latency_us, Some(0));
    let e = err(&format!("cpu_dma_latency_us: -5\n{GOOD}"));
    assert_eq!((e.line, e.key.as_str()), (Some(1), "cpu_dma_latency_us"), "{e}");
}

#[test]
fn cpus_pin_a_node_and_a_missing_cpu_names_the_line() {
    let last = *crate::affinity::CpuSet::allowed().unwrap().cpus().last().unwrap();
    let text = format!(
        "\
transport: inproc
composition: single_process
nodes:
  - node: test_talker
    name: talker
    params: {{ rate_hz: 100.0, topic: chatter, count: 5 }}
    on_exit: shutdown
    cpus: [{last}]
  - node: test_listener
    name: listener
    params: {{ topic: chatter }}
"
    );
    let l = parse(Path::new("g.launch.yaml"), &text, &kinds()).expect("valid");
    assert_eq!(l.nodes[0].entry.cpus, vec![last]);
    assert!(l.nodes[1].entry.cpus.is_empty());
    let report = run(&l, &kinds(), Path::new("/nonexistent/tjy"), &Stop::new());
    assert!(report.ok, "{report:?}");
    let e = err("nodes:\n  - node: test_talker\n    name: a\n    cpus: [4095]\n");
    assert_eq!((e.line, e.key.as_str()), (Some(4), "nodes[0].cpus"), "{e}");
    assert!(e.what.contains("CPU 4095 is not one this process may run on"), "{e}");
    let e = err("nodes:\n  - node: test_talker\n    name: a\n    cpus: [-1]\n");
    assert!(e.key.contains("cpus"), "{e}");
}
