//! The client against the server: a batched world's step replies, decoded into buffers, are the
//! core's outputs bit for bit; in-band errors keep their kind; a stopped server is named.

use std::time::Duration;

use formation_core::env::batch::{Autoreset, BatchEnv};
use formation_core::scenario::builtin;
use formation_core::{EnvOptions, Kind};
use formation_server::client::{decode_step, ClientError, ConnectOptions, Dest, RemoteWorld, Target, Value};
use formation_server::{serve, Config};

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap()
}

#[test]
fn a_batched_world_steps_as_the_core_batch() {
    let server = serve(Config { port: 0, ..Default::default() }).unwrap();
    let address = format!("127.0.0.1:{}", server.port());
    let rt = runtime();
    let b = 5;
    let settings = vec![
        ("scenario".to_string(), Value::Str("paper_fig2_v0".into())),
        ("num_envs".to_string(), Value::Int(b as i64)),
        ("max_cycles".to_string(), Value::Int(20)),
    ];
    let mut world = rt.block_on(RemoteWorld::create(&address, &ConnectOptions::default(), &settings)).unwrap();
    assert_eq!(world.num_envs, Some(b));
    let opts: EnvOptions = serde_json::from_str(r#"{"max_cycles": 20}"#).unwrap();
    let mut local = BatchEnv::new(builtin::load("paper_fig2_v0").unwrap(), opts, b, 1, Autoreset::NextStep).unwrap();
    let mut out = local.buffers();
    local.reset(&[], &[], out.outputs()).unwrap();
    let k = local.num_agents();
    let uids: Vec<u64> = ["obs", "reward", "terminated", "episode_length"].iter().map(|n| world.uids[*n]).collect();
    let seeds: Vec<u64> = (0..b as u64).map(|i| 40 + i).collect();
    world.send_reset(Some(&seeds), None, &uids).unwrap();
    let _ = rt.block_on(world.recv_reset(world.deadline())).unwrap();
    local.reset(&seeds, &[], out.outputs()).unwrap();
    let mut scratch = vec![];
    let (mut obs, mut rew, mut term, mut len) =
        (vec![0f32; out.obs.len()], vec![0f64; out.reward.len()], vec![false; b], vec![0u32; b]);
    let mut ends = 0;
    for t in 0..60 {
        // Actions a float32 can hold, so that both sides step the same values.
        let a: Vec<f64> = (0..b * k * 2).map(|i| f64::from(((i * 7 + t * 3) % 11) as f32 / 5.0 - 1.0)).collect();
        world.send_step(&a, &uids, &mut scratch).unwrap();
        let step = rt.block_on(world.recv_step(world.deadline())).unwrap();
        let mut targets = [
            Target { uid: uids[0], name: "obs", dest: Dest::F32(&mut obs) },
            Target { uid: uids[1], name: "reward", dest: Dest::F64(&mut rew) },
            Target { uid: uids[2], name: "terminated", dest: Dest::Bool(&mut term) },
            Target { uid: uids[3], name: "episode_length", dest: Dest::U32(&mut len) },
        ];
        decode_step(&step, &mut targets).unwrap();
        local.step(&a, out.outputs()).unwrap();
        assert_eq!(obs, out.obs, "step {t}");
        assert_eq!(rew, out.reward, "step {t}");
        assert_eq!(term, out.terminated, "step {t}");
        assert_eq!(len, out.episode_length, "step {t}");
        ends += out.truncated.iter().filter(|&&x| x).count();
    }
    assert!(ends >= b, "every env ended at least once (max_cycles 20)");

    // An action out of the box is clipped; a NaN is the core's Action error, in band.
    let bad = vec![f64::NAN; b * k * 2];
    world.send_step(&bad, &uids, &mut scratch).unwrap();
    match rt.block_on(world.recv_step(world.deadline())) {
        Err(ClientError::Answered(f)) => assert_eq!(f.kind, Some(Kind::Action), "{f}"),
        other => panic!("expected an in-band Action error, got {:?}", other.err()),
    }
    rt.block_on(world.close()).unwrap();
    assert_eq!(server.worlds(), 0);

    // A server that stops answering: the wait ends at the timeout, naming the server.
    let opts = ConnectOptions { timeout: Duration::from_millis(300), ..Default::default() };
    let mut world = rt.block_on(RemoteWorld::create(&address, &opts, &settings)).unwrap();
    server.stop(Duration::from_millis(100));
    world.send_step(&vec![0.0; b * k * 2], &uids, &mut scratch).ok();
    match rt.block_on(world.recv_step(world.deadline())) {
        Err(ClientError::Lost(f)) => assert!(f.message.contains(&address), "{f}"),
        other => panic!("expected a lost stream, got {:?}", other.err()),
    }
}

#[test]
fn an_unreachable_server_is_an_error_within_the_timeout() {
    let rt = runtime();
    let opts = ConnectOptions { timeout: Duration::from_millis(500), ..Default::default() };
    let t0 = std::time::Instant::now();
    let settings = [("scenario".to_string(), Value::Str("paper_fig1_v0".into()))];
    let r = rt.block_on(RemoteWorld::create("127.0.0.1:1", &opts, &settings));
    assert!(matches!(r, Err(ClientError::Unreachable(ref m)) if m.contains("127.0.0.1:1")), "{:?}", r.err());
    assert!(t0.elapsed() < Duration::from_secs(2));
}
