//! Where a batched step's time goes, for profiling the server and the client (not a product
//! benchmark: `benchmarks/server.py` is): a world stepped in process (the step, its reply's
//! wire encoding, a plain copy of as many bytes), then the same world on a formation-server in
//! a child process through the Rust client on a current-thread runtime, as the binding drives
//! it (the round trip to the reply's bytes, their decode into buffers), with the CPU time and
//! page faults of both processes per step; last a raw TCP round trip of the reply's bytes between
//! two processes (this binary as `tcp-peer`), the transport floor.
//!
//! ```text
//! cargo build --release -p formation-server --features wire-breakdown --example wire_breakdown --bin formation-server
//! target/release/examples/wire_breakdown [B=4096] [STEPS=200] [SERVER=target/release/formation-server]
//! THREADS=1 target/release/examples/wire_breakdown 1024   # the remote world's num_threads
//! SERVER_THREADS=1 target/release/examples/wire_breakdown 64   # the server's async threads (2)
//! SERVER_WRAP="valgrind --tool=callgrind" target/release/examples/wire_breakdown 4096 60   # the server's instructions
//! ```
//! The workload is paper_fig1_v0 with random actions (one of 4 fixed uniform draws per step, as
//! `benchmarks/server.py`'s), every output requested.
use std::time::Instant;

use formation_server::client::{decode_step, ConnectOptions, Dest, RemoteWorld, Target, Value};
use formation_server::tensor;
use formation_server::world::{Limits, World};

fn med(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2] * 1e3
}

/// (user + system CPU seconds, minor page faults) of a process, from /proc (`SPLIT=1` prints
/// user and system apart).
fn cpu(pid: u32) -> (f64, u64) {
    let s = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    let rest = &s[s.rfind(')').unwrap() + 2..];
    let f: Vec<&str> = rest.split(' ').collect();
    // fields after ")": state(0) ppid(1) ... minflt(7) ... utime(11) stime(12)
    // Clock ticks of 1/100 s (USER_HZ on Linux).
    let tick = 100.0;
    let ut: f64 = f[11].parse::<f64>().unwrap() / tick;
    let st: f64 = f[12].parse::<f64>().unwrap() / tick;
    if std::env::var("SPLIT").is_ok() {
        eprintln!("pid {pid}: user {ut:.2} s sys {st:.2} s");
    }
    (ut + st, f[7].parse().unwrap())
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.get(1).map(String::as_str) == Some("tcp-peer") {
        return tcp_peer();
    }
    let b: usize = args.get(1).map_or(4096, |s| s.parse().unwrap());
    let n: usize = args.get(2).map_or(200, |s| s.parse().unwrap());
    let bin = args.get(3).cloned().unwrap_or("target/release/formation-server".into());
    let limits = Limits { max_env_agents: 1 << 22, max_response_bytes: 64 << 20 };
    let settings = vec![
        ("scenario".to_string(), serde_json::json!("paper_fig1_v0")),
        ("num_envs".to_string(), serde_json::json!(b)),
    ];
    let mut w = World::create(&settings, &limits).unwrap();
    let draws = random_actions(b * 3 * 2);
    let acts: Vec<_> =
        draws.iter().map(|d| tensor::floats(&w.action_spec().shape, d.iter().map(|&x| x as f32).collect())).collect();
    let uids: Vec<u64> = (1..=w.num_observations() as u64).collect();
    let (mut ts, mut te, mut tc) = (vec![], vec![], vec![]);
    let me0 = cpu(std::process::id());
    let mut buf = Vec::with_capacity(w.wire_bound(&uids) + 64);
    let mut dst = vec![0u8; w.wire_bound(&uids) + 64];
    // `GAP_US=g`: the in-process loop sleeps g us between steps, as the server idles while a
    // reply travels and the client decodes it (the pool's threads fall asleep meanwhile).
    let gap = std::time::Duration::from_micros(std::env::var("GAP_US").map_or(0, |g| g.parse().expect("GAP_US")));
    for i in 0..n {
        if !gap.is_zero() {
            std::thread::sleep(gap);
        }
        let t0 = Instant::now();
        w.set_action(&acts[i % 4]).unwrap();
        w.step().unwrap();
        let t1 = Instant::now();
        buf.clear();
        for &u in &uids {
            w.observe_wire(u, &mut buf);
        }
        let t2 = Instant::now();
        dst[..buf.len()].copy_from_slice(&buf);
        let t3 = Instant::now();
        ts.push((t1 - t0).as_secs_f64());
        te.push((t2 - t1).as_secs_f64());
        tc.push((t3 - t2).as_secs_f64());
    }
    let me1 = cpu(std::process::id());
    println!(
        "in-process cpu per step {:.3} ms, {} faults",
        (me1.0 - me0.0) / n as f64 * 1e3,
        (me1.1 - me0.1) / n as u64
    );
    println!(
        "in-process B={b}: step {:.3} ms, wire encode {:.3} ms, memcpy {:.3} ms of {} bytes",
        med(ts),
        med(te),
        med(tc),
        buf.len()
    );

    // A server in a child process.
    let wrap = std::env::var("SERVER_WRAP").unwrap_or_default();
    let mut cmd: Vec<String> = wrap.split_whitespace().map(String::from).collect();
    cmd.push(bin.clone());
    let mut child = std::process::Command::new(&cmd[0])
        .args(&cmd[1..])
        .args(["--port", "0", "--threads", &std::env::var("SERVER_THREADS").unwrap_or("2".into())])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("server binary");
    let mut line = String::new();
    std::io::BufRead::read_line(&mut std::io::BufReader::new(child.stdout.as_mut().unwrap()), &mut line).unwrap();
    let addr = line.trim().rsplit(' ').next().unwrap().to_string();
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let mut world = rt.block_on(RemoteWorld::create(&addr, &ConnectOptions::default(), &remote_settings(b))).unwrap();
    let spec: serde_json::Value = serde_json::from_str(&world.spec_json).unwrap();
    let outs: Vec<(String, String, usize)> = spec["outputs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|o| {
            let per: usize = o["shape"].as_array().unwrap().iter().map(|d| d.as_u64().unwrap() as usize).product();
            (o["name"].as_str().unwrap().to_string(), o["dtype"].as_str().unwrap().to_string(), per * b)
        })
        .collect();
    let requested: Vec<u64> = outs.iter().map(|(name, _, _)| world.uids[name]).collect();
    let mut f32s: Vec<Vec<f32>> = vec![];
    let mut f64s: Vec<Vec<f64>> = vec![];
    let mut bools: Vec<Vec<bool>> = vec![];
    let mut u32s: Vec<Vec<u32>> = vec![];
    for (_, d, len) in &outs {
        match d.as_str() {
            "float32" => f32s.push(vec![0.0; *len]),
            "float64" => f64s.push(vec![0.0; *len]),
            "bool" => bools.push(vec![false; *len]),
            _ => u32s.push(vec![0; *len]),
        }
    }
    let actions = draws;
    let mut scratch = vec![];
    let (mut tr, mut td) = (vec![], vec![]);
    world.send_reset(None, None, &requested).unwrap();
    rt.block_on(world.recv_reset(world.deadline())).unwrap();
    let (c0, s0) = (cpu(std::process::id()), cpu(child.id()));
    let w0 = Instant::now();
    for i in 0..n {
        let t0 = Instant::now();
        world.send_step(&actions[i % 4], &requested, &mut scratch).unwrap();
        let reply = rt.block_on(world.recv_step(world.deadline())).unwrap();
        let t1 = Instant::now();
        let (mut i32_, mut i64_, mut ib, mut iu) =
            (f32s.iter_mut(), f64s.iter_mut(), bools.iter_mut(), u32s.iter_mut());
        let mut targets: Vec<Target<'_>> = outs
            .iter()
            .zip(&requested)
            .map(|((name, d, _), &uid)| Target {
                uid,
                name,
                dest: match d.as_str() {
                    "float32" => Dest::F32(i32_.next().unwrap()),
                    "float64" => Dest::F64(i64_.next().unwrap()),
                    "bool" => Dest::Bool(ib.next().unwrap()),
                    _ => Dest::U32(iu.next().unwrap()),
                },
            })
            .collect();
        decode_step(&reply, &mut targets).unwrap();
        let t2 = Instant::now();
        tr.push((t1 - t0).as_secs_f64());
        td.push((t2 - t1).as_secs_f64());
    }
    let wall = w0.elapsed().as_secs_f64();
    let (c1, s1) = (cpu(std::process::id()), cpu(child.id()));
    println!(
        "per step: wall {:.3} ms, client cpu {:.3} ms ({} faults), server cpu {:.3} ms ({} faults)",
        wall / n as f64 * 1e3,
        (c1.0 - c0.0) / n as f64 * 1e3,
        (c1.1 - c0.1) / n as u64,
        (s1.0 - s0.0) / n as f64 * 1e3,
        (s1.1 - s0.1) / n as u64
    );
    let mut q = tr.clone();
    q.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let pct = |p: f64| q[((q.len() - 1) as f64 * p) as usize] * 1e3;
    println!(
        "remote B={b}: send..reply bytes {:.3} ms (p10 {:.3} p90 {:.3}), decode {:.3} ms",
        med(tr),
        pct(0.1),
        pct(0.9),
        med(td)
    );
    drop(world);
    terminate(child.id());
    let _ = child.wait();
    let floor = raw_tcp(buf.len(), n);
    println!(
        "raw TCP B={b}: an 8-byte request and a reply of {} bytes between two processes {:.3} ms (the floor's transport)",
        buf.len(),
        floor
    );
}

/// Median ms of `n` raw TCP round trips (8 bytes out, `size` back) to a `tcp-peer` child.
fn raw_tcp(size: usize, n: usize) -> f64 {
    use std::io::{Read, Write};
    let exe = std::env::current_exe().unwrap();
    let mut peer =
        std::process::Command::new(exe).arg("tcp-peer").stdout(std::process::Stdio::piped()).spawn().unwrap();
    let mut line = String::new();
    std::io::BufRead::read_line(&mut std::io::BufReader::new(peer.stdout.as_mut().unwrap()), &mut line).unwrap();
    let mut s = std::net::TcpStream::connect(("127.0.0.1", line.trim().parse::<u16>().unwrap())).unwrap();
    s.set_nodelay(true).unwrap();
    let mut buf = vec![0u8; size];
    let mut ts = vec![];
    for _ in 0..n {
        let t0 = Instant::now();
        s.write_all(&(size as u64).to_le_bytes()).unwrap();
        s.read_exact(&mut buf).unwrap();
        ts.push(t0.elapsed().as_secs_f64());
    }
    drop(s);
    let _ = peer.wait();
    med(ts)
}

/// The raw TCP peer: answers each 8-byte size with that many bytes, until the connection ends.
fn tcp_peer() {
    use std::io::{Read, Write};
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    println!("{}", l.local_addr().unwrap().port());
    let (mut c, _) = l.accept().unwrap();
    c.set_nodelay(true).unwrap();
    let mut out = vec![7u8; 0];
    let mut head = [0u8; 8];
    while c.read_exact(&mut head).is_ok() {
        let size = u64::from_le_bytes(head) as usize;
        out.resize(size, 7);
        if c.write_all(&out).is_err() {
            break;
        }
    }
}

/// The remote world's settings; `THREADS=n` adds `num_threads` (the server's default otherwise).
fn remote_settings(b: usize) -> Vec<(String, Value)> {
    let mut s =
        vec![("scenario".into(), Value::Str("paper_fig1_v0".into())), ("num_envs".into(), Value::Int(b as i64))];
    if let Ok(t) = std::env::var("THREADS") {
        s.push(("num_threads".into(), Value::Int(t.parse().expect("THREADS: an integer"))));
    }
    s
}

/// 4 fixed draws of `n` actions, uniform in [-1, 1) (float32 values, as the wire carries).
fn random_actions(n: usize) -> Vec<Vec<f64>> {
    let mut x: u64 = 0x9e37_79b9_7f4a_7c15;
    (0..4)
        .map(|_| {
            (0..n)
                .map(|_| {
                    x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    f64::from(((x >> 40) as f32) / (1u64 << 24) as f32 * 2.0 - 1.0)
                })
                .collect()
        })
        .collect()
}

/// SIGTERM, so that a profiler around the server writes its output.
fn terminate(pid: u32) {
    let _ = std::process::Command::new("kill").arg("-TERM").arg(pid.to_string()).status();
}
