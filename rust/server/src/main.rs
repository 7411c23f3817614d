//! The standalone server, for machines without Python:
//! `formation-server [--host 127.0.0.1] [--port 50051] [--token-file F] [--tls-cert C --tls-key K] ...`.

use std::time::Duration;

use formation_server::{serve, Config, Tls};

const HELP: &str = "\
formation-server: formation-gym's environments over dm_env_rpc v1 (gRPC).

Usage: formation-server [options]

  --host H              address to bind (default 127.0.0.1; another needs a token, TLS or --insecure)
  --port P              port (default 50051; 0 picks a free one, printed on stdout)
  --threads N           async runtime threads (default 2; requests are answered on them)
  --token-file F        clients must send `authorization: Bearer <token>` (the file's first line);
                        the FORMATION_GYM_TOKEN environment variable works the same
  --tls-cert C          serve TLS (rustls) with this PEM certificate chain; needs --tls-key
  --tls-key K           the PEM private key of --tls-cert (read once at start, never logged)
  --insecure            allow a non-loopback --host without a token or TLS (warns)
  --max-connections N   default 256
  --max-worlds N        default 64
  --max-env-agents N    largest num_envs x robots of one world (default 4194304)
  --max-message-mb N    largest request or response, MiB (default 64)
  --keepalive S         HTTP/2 ping interval and timeout, seconds (default 10)
  --help                this text

Once bound it prints `formation-server listening on HOST:PORT` on stdout. SIGINT or SIGTERM
stop it gracefully (in-flight replies are sent, streams end with UNAVAILABLE).";

fn parse<T: std::str::FromStr>(flag: &str, v: Option<String>) -> Result<T, String> {
    let v = v.ok_or_else(|| format!("{flag}: needs a value"))?;
    v.parse().map_err(|_| format!("{flag}: not a valid value: {v:?}"))
}

fn config(args: Vec<String>) -> Result<Option<Config>, String> {
    let mut c = Config::default();
    let mut token_file: Option<String> = None;
    let (mut tls_cert, mut tls_key): (Option<String>, Option<String>) = (None, None);
    let mut it = args.into_iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--help" | "-h" => return Ok(None),
            "--host" => c.host = parse("--host", it.next())?,
            "--port" => c.port = parse("--port", it.next())?,
            "--threads" => c.threads = parse("--threads", it.next())?,
            "--token-file" => token_file = Some(parse("--token-file", it.next())?),
            "--tls-cert" => tls_cert = Some(parse("--tls-cert", it.next())?),
            "--tls-key" => tls_key = Some(parse("--tls-key", it.next())?),
            "--insecure" => c.insecure = true,
            "--max-connections" => c.limits.max_connections = parse("--max-connections", it.next())?,
            "--max-worlds" => c.limits.max_worlds = parse("--max-worlds", it.next())?,
            "--max-env-agents" => c.limits.world.max_env_agents = parse("--max-env-agents", it.next())?,
            "--max-message-mb" => {
                let mb: usize = parse("--max-message-mb", it.next())?;
                c.max_message_bytes = mb << 20;
                c.limits.world.max_response_bytes = mb << 20;
            }
            "--keepalive" => {
                let s: f64 = parse("--keepalive", it.next())?;
                if !(s.is_finite() && s > 0.0) {
                    return Err(format!("--keepalive: must be > 0, got {s}"));
                }
                c.keepalive = Duration::from_secs_f64(s);
                c.keepalive_timeout = Duration::from_secs_f64(s);
            }
            other => return Err(format!("unknown argument {other:?} (see --help)")),
        }
    }
    let read = |flag: &str, f: &str| std::fs::read(f).map_err(|e| format!("{flag}: cannot read {f:?}: {e}"));
    c.tls = match (tls_cert, tls_key) {
        (None, None) => None,
        (Some(cert), Some(key)) => {
            Some(Tls { cert_pem: read("--tls-cert", &cert)?, key_pem: read("--tls-key", &key)? })
        }
        (Some(_), None) => return Err("--tls-cert: needs --tls-key (the certificate's private key)".into()),
        (None, Some(_)) => return Err("--tls-key: needs --tls-cert (the certificate it belongs to)".into()),
    };
    c.token = match token_file {
        Some(f) => {
            let text = std::fs::read_to_string(&f).map_err(|e| format!("--token-file: cannot read {f:?}: {e}"))?;
            Some(text.lines().next().unwrap_or("").trim().to_string())
        }
        None => std::env::var("FORMATION_GYM_TOKEN").ok().map(|t| t.trim().to_string()),
    };
    Ok(Some(c))
}

fn main() {
    let c = match config(std::env::args().skip(1).collect()) {
        Ok(Some(c)) => c,
        Ok(None) => {
            println!("{HELP}");
            return;
        }
        Err(e) => {
            eprintln!("formation-server: {e}");
            std::process::exit(2);
        }
    };
    let handle = match serve(c) {
        Ok(h) => h,
        Err(e) => {
            eprintln!("formation-server: {e}");
            std::process::exit(1);
        }
    };
    // Tests and scripts read the port from this line.
    println!("formation-server listening on {}", handle.addr());
    use std::io::Write;
    let _ = std::io::stdout().flush();
    handle.wait_for_signal();
    eprintln!("formation-server: stopping");
    handle.stop(Duration::from_secs(2));
}
