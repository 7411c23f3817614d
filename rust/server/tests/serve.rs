//! The Rust API the Python binding uses: serve() binds before returning, port 0 picks a port,
//! errors are clear, stop() frees the port.

use std::time::{Duration, Instant};

use formation_server::{serve, Config};

fn local(port: u16) -> Config {
    Config { port, ..Config::default() }
}

#[test]
fn port_0_binds_a_free_port_and_stop_frees_it() {
    let h = serve(local(0)).unwrap();
    let port = h.port();
    assert_ne!(port, 0);
    assert!(std::net::TcpStream::connect(("127.0.0.1", port)).is_ok());
    let e = serve(local(port)).err().unwrap();
    assert!(e.starts_with(&format!("cannot listen on 127.0.0.1:{port}")), "{e}");
    let t0 = Instant::now();
    h.stop(Duration::from_secs(2));
    assert!(t0.elapsed() < Duration::from_secs(3));
    serve(local(port)).unwrap().stop(Duration::ZERO);
}

#[test]
fn a_non_loopback_host_needs_a_token_or_insecure() {
    let e = serve(Config { host: "0.0.0.0".into(), port: 0, ..Config::default() }).err().unwrap();
    assert!(e.contains("refusing to serve on 0.0.0.0 without a token"), "{e}");
    let e = serve(Config { token: Some(String::new()), port: 0, ..Config::default() }).err().unwrap();
    assert_eq!(e, "the token is empty");
    let e =
        serve(Config { host: "not-an-address".into(), port: 0, insecure: true, ..Config::default() }).err().unwrap();
    assert!(e.starts_with("host: "), "{e}");
}
