//! A dm_env_rpc client (feature `client`): one `Process` stream per connection over tonic,
//! requests and replies as wire bytes, and a step's observations decoded from the reply's bytes
//! straight into the caller's buffers (no `Tensor` built per observation). It speaks the
//! protocol only, so it works against any compliant server for the requests it sends.
//!
//! A reply later than the connection's timeout, or a stream that breaks, closes the connection
//! for good: every later call fails with the same error, which names the server's address.

use std::collections::{HashMap, VecDeque};
use std::pin::Pin;
use std::task::{Context, Poll};
use std::time::Duration;

use http_body::{Body, Frame};
use prost::bytes::Bytes;
use prost::Message;
use tokio::sync::mpsc;
use tokio::time::Instant;
use tonic::codegen::{http, Service};
use tonic::transport::{Channel, ClientTlsConfig, Endpoint};
pub use tonic::Code;
use tonic::Status;

use crate::error::{Failure, KIND_TYPE_URL};
use crate::error_chain;
use crate::gen::dm_env_rpc::v1 as pb;
use crate::gen::dm_env_rpc::v1::environment_request::Payload as Req;
use crate::gen::dm_env_rpc::v1::extensions::properties as props;

const PROCESS_PATH: &str = "/dm_env_rpc.v1.Environment/Process";
const PROPERTY_REQUEST: &str = "type.googleapis.com/dm_env_rpc.v1.extensions.properties.PropertyRequest";

/// Why a call failed.
#[derive(Clone, Debug, PartialEq)]
pub enum ClientError {
    /// No channel to the server within the timeout (down, wrong address, TLS mismatch).
    Unreachable(String),
    /// The server answered the request with an in-band error (the stream stays usable).
    Answered(Failure),
    /// The stream ended, broke or timed out: the connection is closed.
    Lost(Failure),
}

impl std::fmt::Display for ClientError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ClientError::Unreachable(m) => f.write_str(m),
            ClientError::Answered(e) | ClientError::Lost(e) => write!(f, "{e}"),
        }
    }
}

/// A call's result.
pub type Result<T> = std::result::Result<T, ClientError>;

/// How to connect.
#[derive(Clone, Debug)]
pub struct ConnectOptions {
    /// The wait for the channel, and for each reply.
    pub timeout: Duration,
    /// Sent as `authorization: Bearer <token>`.
    pub token: Option<String>,
    /// PEM certificate(s) to trust: the server speaks TLS.
    pub tls_ca: Option<Vec<u8>>,
    /// Largest reply, bytes.
    pub max_message_bytes: usize,
}

impl Default for ConnectOptions {
    fn default() -> Self {
        ConnectOptions { timeout: Duration::from_secs(30), token: None, tls_ca: None, max_message_bytes: 1 << 30 }
    }
}

/// The server certificate check: a certificate given in `tls_ca` is trusted as it is (a
/// self-signed server's own certificate, which `openssl req -x509` marks as a CA: webpki
/// refuses a CA as a server's certificate, grpcio's BoringSSL takes it); any other must chain
/// to one of them and name the host, as webpki checks. The handshake's signatures are always
/// checked, so the server must hold the certificate's key.
mod pinned {
    use std::sync::Arc;

    use rustls::client::danger::{HandshakeSignatureValid, ServerCertVerified, ServerCertVerifier};
    use rustls::client::WebPkiServerVerifier;
    use rustls::crypto::{verify_tls12_signature, verify_tls13_signature, WebPkiSupportedAlgorithms};
    use rustls::pki_types::pem::PemObject;
    use rustls::pki_types::{CertificateDer, ServerName, UnixTime};
    use rustls::{DigitallySignedStruct, RootCertStore, SignatureScheme};

    #[derive(Debug)]
    pub struct Verifier {
        pinned: Vec<CertificateDer<'static>>,
        chained: Arc<WebPkiServerVerifier>,
        algorithms: WebPkiSupportedAlgorithms,
    }

    impl Verifier {
        pub fn new(pem: &[u8]) -> Result<Verifier, String> {
            let pinned = CertificateDer::pem_slice_iter(pem)
                .collect::<Result<Vec<_>, _>>()
                .map_err(|e| format!("not PEM certificates ({e})"))?;
            if pinned.is_empty() {
                return Err("no certificate in the PEM text".into());
            }
            let mut roots = RootCertStore::empty();
            let (added, _) = roots.add_parsable_certificates(pinned.iter().cloned());
            if added == 0 {
                return Err("no certificate in it parses as X.509".into());
            }
            // Only its signature algorithms are used here (tonic's connection has its own provider);
            // deprecated for its key exchanges, which this check never touches.
            #[allow(deprecated)]
            let provider = Arc::new(rustls::crypto::ring::default_provider());
            let algorithms = provider.signature_verification_algorithms;
            let chained = WebPkiServerVerifier::builder_with_provider(Arc::new(roots), provider)
                .build()
                .map_err(|e| format!("cannot check certificates with it ({e})"))?;
            Ok(Verifier { pinned, chained, algorithms })
        }
    }

    impl ServerCertVerifier for Verifier {
        fn verify_server_cert(
            &self,
            end_entity: &CertificateDer<'_>,
            intermediates: &[CertificateDer<'_>],
            server_name: &ServerName<'_>,
            ocsp_response: &[u8],
            now: UnixTime,
        ) -> Result<ServerCertVerified, rustls::Error> {
            if self.pinned.iter().any(|c| c.as_ref() == end_entity.as_ref()) {
                return Ok(ServerCertVerified::assertion());
            }
            self.chained.verify_server_cert(end_entity, intermediates, server_name, ocsp_response, now)
        }
        fn verify_tls12_signature(
            &self,
            message: &[u8],
            cert: &CertificateDer<'_>,
            dss: &DigitallySignedStruct,
        ) -> Result<HandshakeSignatureValid, rustls::Error> {
            verify_tls12_signature(message, cert, dss, &self.algorithms)
        }
        fn verify_tls13_signature(
            &self,
            message: &[u8],
            cert: &CertificateDer<'_>,
            dss: &DigitallySignedStruct,
        ) -> Result<HandshakeSignatureValid, rustls::Error> {
            verify_tls13_signature(message, cert, dss, &self.algorithms)
        }
        fn supported_verify_schemes(&self) -> Vec<SignatureScheme> {
            self.algorithms.supported_schemes()
        }
    }
}

/// The request body: the frames queued by [`Connection::send`], as they come.
struct RequestBody {
    rx: mpsc::Receiver<Bytes>,
}

impl Body for RequestBody {
    type Data = Bytes;
    type Error = Status;
    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<std::result::Result<Frame<Bytes>, Status>>> {
        self.rx.poll_recv(cx).map(|b| b.map(|b| Ok(Frame::data(b))))
    }
}

/// `message` as a gRPC frame: uncompressed, its length big-endian, then its bytes.
fn frame(message: &impl Message) -> Bytes {
    crate::tensor::wire::framed(message).into()
}

/// One `Process` stream.
pub struct Connection {
    address: String,
    tx: mpsc::Sender<Bytes>,
    /// The response body, and its DATA chunks not yet taken as messages.
    body: tonic::body::Body,
    framer: Framer,
    max_message_bytes: usize,
    timeout: Duration,
    /// The requests whose replies are due, oldest first (their names, for errors).
    due: std::collections::VecDeque<&'static str>,
    /// Set once the stream failed: every later call returns it.
    lost: Option<Failure>,
}

/// Seconds as Python prints a float (`1.0`, `0.25`), so both clients' messages read alike.
fn seconds(d: Duration) -> String {
    let s = d.as_secs_f64();
    if s.fract() == 0.0 {
        format!("{s:.1}")
    } else {
        format!("{s}")
    }
}

/// The name of a request's payload (dm_env_rpc's field names), from its gRPC frame.
fn request_name(frame: &[u8]) -> &'static str {
    match frame.get(5).map(|b| b >> 3) {
        Some(1) => "create_world",
        Some(2) => "join_world",
        Some(3) => "step",
        Some(4) => "reset",
        Some(5) => "reset_world",
        Some(6) => "leave_world",
        Some(7) => "destroy_world",
        Some(15) => "extension",
        _ => "a request",
    }
}

impl Connection {
    /// Opens a stream to `address` (`host:port`) within `opts.timeout`.
    pub async fn open(address: &str, opts: &ConnectOptions) -> Result<Connection> {
        let unreachable = |why: String| {
            let hint = if opts.tls_ca.is_none() {
                "is it running, and a plaintext server?"
            } else {
                "is it running, and a TLS server?"
            };
            ClientError::Unreachable(format!(
                "cannot reach formation-server at {address} within {} s ({why}; {hint} A TLS server needs tls_ca=its \
                 certificate; TLS to a plaintext server, or plaintext to a TLS one, never connects)",
                seconds(opts.timeout)
            ))
        };
        let scheme = if opts.tls_ca.is_some() { "https" } else { "http" };
        let mut ep = Endpoint::from_shared(format!("{scheme}://{address}"))
            .map_err(|e| {
                ClientError::Unreachable(format!("address: {address:?} is not host:port ({})", error_chain(&e)))
            })?
            .connect_timeout(opts.timeout)
            .tcp_nodelay(true)
            // Batched replies are megabytes: the server never waits on the client's window.
            .initial_stream_window_size(Some(64 << 20))
            .initial_connection_window_size(Some(64 << 20))
            // And in frames as large as HTTP/2 allows: 16 KiB frames cost a header and a wake-up each.
            .max_frame_size(Some((1 << 24) - 1))
            .http2_keep_alive_interval(Duration::from_secs(10))
            .keep_alive_timeout(opts.timeout)
            .keep_alive_while_idle(true);
        if let Some(pem) = &opts.tls_ca {
            let host = address.rsplit_once(':').map_or(address, |(h, _)| h).trim_matches(['[', ']']);
            let tls = ClientTlsConfig::new().domain_name(host);
            let verifier = pinned::Verifier::new(pem).map_err(|e| ClientError::Unreachable(format!("tls_ca: {e}")))?;
            ep = ep
                .tls_config_with_verifier(tls, std::sync::Arc::new(verifier))
                .map_err(|e| unreachable(error_chain(&e)))?;
        }
        let channel = match tokio::time::timeout(opts.timeout, ep.connect()).await {
            Err(_) => return Err(unreachable("no channel".into())),
            Ok(Err(e)) => return Err(unreachable(error_chain(&e))),
            Ok(Ok(c)) => c,
        };
        let (tx, rx) = mpsc::channel::<Bytes>(16);
        let uri = format!("{scheme}://{address}{PROCESS_PATH}");
        let mut request = http::Request::builder()
            .method(http::Method::POST)
            .uri(uri)
            .version(http::Version::HTTP_2)
            .header(http::header::TE, "trailers")
            .header(http::header::CONTENT_TYPE, "application/grpc")
            .body(tonic::body::Body::new(RequestBody { rx }))
            .map_err(|e| ClientError::Unreachable(format!("address: {address:?} is not host:port ({e})")))?;
        if let Some(t) = &opts.token {
            let value = format!("Bearer {t}")
                .parse()
                .map_err(|_| ClientError::Unreachable("token: not valid in an HTTP header".into()))?;
            request.headers_mut().insert(http::header::AUTHORIZATION, value);
        }
        let lost = |s: Status| ClientError::Lost(stream_failure(address, &s));
        let start = async {
            let mut channel: Channel = channel;
            std::future::poll_fn(|cx| channel.poll_ready(cx))
                .await
                .map_err(|e| ClientError::Unreachable(error_chain(&e)))?;
            channel.call(request).await.map_err(|e| lost(Status::from_error(Box::new(e))))
        };
        let response = match tokio::time::timeout(opts.timeout, start).await {
            Err(_) => return Err(unreachable("no answer to the stream's start".into())),
            Ok(r) => r?,
        };
        // A refused stream (a wrong token, too many connections) is answered with its status
        // in the headers and no body.
        if let Some(status) = Status::from_header_map(response.headers()) {
            return Err(lost(if status.code() == Code::Ok {
                Status::unavailable("the stream ended before any reply")
            } else {
                status
            }));
        }
        if response.status() != http::StatusCode::OK {
            return Err(lost(Status::unavailable(format!("HTTP status {} (not a gRPC server?)", response.status()))));
        }
        Ok(Connection {
            address: address.to_string(),
            tx,
            body: response.into_body(),
            framer: Framer::default(),
            max_message_bytes: opts.max_message_bytes,
            timeout: opts.timeout,
            due: Default::default(),
            lost: None,
        })
    }

    /// The server's address.
    pub fn address(&self) -> &str {
        &self.address
    }

    /// The deadline of a reply to a request sent now.
    pub fn deadline(&self) -> Instant {
        Instant::now() + self.timeout
    }

    /// Lets the transport take the queued requests and write them to the socket, for a runtime
    /// driven only by its caller (a current-thread runtime): until all are taken by the request
    /// body, then a few turns more for HTTP/2 to write them (each turn runs every ready task and
    /// polls the sockets once). Bounded; a request left unwritten goes out with the next wait.
    pub async fn flush(&mut self) {
        for _ in 0..64 {
            if self.tx.capacity() == self.tx.max_capacity() {
                break;
            }
            tokio::task::yield_now().await;
        }
        for _ in 0..3 {
            tokio::task::yield_now().await;
        }
    }

    /// Queues one request's gRPC frame (its reply comes in order, from [`Connection::recv`]).
    pub fn send(&mut self, request: Bytes) -> Result<()> {
        if let Some(f) = &self.lost {
            return Err(ClientError::Lost(f.clone()));
        }
        self.due.push_back(request_name(&request));
        if self.tx.try_send(request).is_err() {
            // The queue holds more requests than a client keeps in flight, or the stream ended.
            let f =
                Failure::new(Code::Unavailable, format!("formation-server at {}: the stream is closed", self.address));
            self.lost = Some(f.clone());
            return Err(ClientError::Lost(f));
        }
        Ok(())
    }

    /// The next reply, by `deadline`: its message as the chunks it arrived in.
    pub async fn recv(&mut self, deadline: Instant) -> Result<Chunks> {
        if let Some(f) = &self.lost {
            return Err(ClientError::Lost(f.clone()));
        }
        let what = self.due.pop_front().unwrap_or("a request");
        let f = match tokio::time::timeout_at(deadline, self.next_message()).await {
            Ok(Ok(m)) => return Ok(m),
            Err(_) => Failure::new(
                Code::DeadlineExceeded,
                format!(
                    "formation-server at {} sent no reply to {what} within timeout = {} s (the server is stopped, \
                     overloaded or unreachable); this connection is cancelled",
                    self.address,
                    seconds(self.timeout)
                ),
            ),
            Ok(Err(f)) => f,
        };
        self.lost = Some(f.clone());
        Err(ClientError::Lost(f))
    }

    /// The next message of the response body: DATA chunks are taken until one is whole.
    async fn next_message(&mut self) -> std::result::Result<Chunks, Failure> {
        loop {
            match self.framer.next(self.max_message_bytes) {
                Ok(Some(m)) => return Ok(m),
                Ok(None) => {}
                Err(e) => return Err(e.failure(&self.address, self.max_message_bytes)),
            }
            let frame = std::future::poll_fn(|cx| Pin::new(&mut self.body).poll_frame(cx)).await;
            match frame {
                Some(Ok(frame)) => match frame.into_data() {
                    Ok(data) => self.framer.push(data),
                    Err(frame) => {
                        // Trailers: the stream's end, with its status.
                        let status = frame.into_trailers().ok().and_then(|t| Status::from_header_map(&t));
                        return Err(match status {
                            Some(s) if s.code() != Code::Ok => stream_failure(&self.address, &s),
                            _ => self.closed(),
                        });
                    }
                },
                Some(Err(status)) => return Err(stream_failure(&self.address, &status)),
                None => return Err(self.closed()),
            }
        }
    }

    fn closed(&self) -> Failure {
        let within = if self.framer.buffered > 0 { " within a reply" } else { "" };
        Failure::new(Code::Unavailable, format!("formation-server at {} closed the stream{within}", self.address))
    }

    /// One request and its reply's payload (`field` of `EnvironmentResponse`).
    pub async fn exchange(&mut self, request: Req, field: u32) -> Result<Bytes> {
        self.send(frame(&pb::EnvironmentRequest { payload: Some(request) }))?;
        let reply = self.recv(self.deadline()).await?;
        payload(&reply, field).map(|p| p.contiguous())
    }
}

/// Received DATA chunks, cut into messages at their gRPC frame prefixes without a copy (a
/// message may span chunks, and a chunk hold several messages).
#[derive(Default)]
struct Framer {
    chunks: VecDeque<Bytes>,
    buffered: usize,
}

/// Why a frame cannot be taken.
#[derive(Debug, PartialEq)]
enum FrameError {
    Compressed,
    TooLarge(usize),
}

impl FrameError {
    fn failure(&self, address: &str, max: usize) -> Failure {
        match self {
            FrameError::Compressed => Failure::new(
                Code::Unimplemented,
                format!("formation-server at {address} sent a compressed reply (this client asks for none)"),
            ),
            FrameError::TooLarge(n) => Failure::new(
                Code::ResourceExhausted,
                format!(
                    "formation-server at {address} sent a reply of {n} bytes, over this client's limit of {max} bytes"
                ),
            ),
        }
    }
}

impl Framer {
    fn push(&mut self, data: Bytes) {
        if !data.is_empty() {
            self.buffered += data.len();
            self.chunks.push_back(data);
        }
    }

    /// The next whole message, if it is buffered; its size is checked from the prefix before
    /// its bytes are waited for.
    fn next(&mut self, max: usize) -> std::result::Result<Option<Chunks>, FrameError> {
        if self.buffered < 5 {
            return Ok(None);
        }
        let mut head = [0u8; 5];
        let mut got = 0;
        for c in &self.chunks {
            let n = (5 - got).min(c.len());
            head[got..got + n].copy_from_slice(&c[..n]);
            got += n;
            if got == 5 {
                break;
            }
        }
        if head[0] != 0 {
            return Err(FrameError::Compressed);
        }
        let len = u32::from_be_bytes([head[1], head[2], head[3], head[4]]) as usize;
        if len > max {
            return Err(FrameError::TooLarge(len));
        }
        if self.buffered < 5 + len {
            return Ok(None);
        }
        self.take(5);
        Ok(Some(Chunks(self.take(len))))
    }

    /// The first `n` buffered bytes (at most as many as are buffered), as chunks.
    fn take(&mut self, mut n: usize) -> Vec<Bytes> {
        let mut parts = Vec::with_capacity(1);
        while n > 0 {
            let Some(front) = self.chunks.front_mut() else { break };
            let part = if front.len() <= n { self.chunks.pop_front().unwrap_or_default() } else { front.split_to(n) };
            n -= part.len();
            self.buffered -= part.len();
            parts.push(part);
        }
        parts
    }
}

/// The gRPC status name of a code (`UNAVAILABLE`, ...).
pub fn code_name(code: Code) -> &'static str {
    match code {
        Code::Ok => "OK",
        Code::Cancelled => "CANCELLED",
        Code::Unknown => "UNKNOWN",
        Code::InvalidArgument => "INVALID_ARGUMENT",
        Code::DeadlineExceeded => "DEADLINE_EXCEEDED",
        Code::NotFound => "NOT_FOUND",
        Code::AlreadyExists => "ALREADY_EXISTS",
        Code::PermissionDenied => "PERMISSION_DENIED",
        Code::ResourceExhausted => "RESOURCE_EXHAUSTED",
        Code::FailedPrecondition => "FAILED_PRECONDITION",
        Code::Aborted => "ABORTED",
        Code::OutOfRange => "OUT_OF_RANGE",
        Code::Unimplemented => "UNIMPLEMENTED",
        Code::Internal => "INTERNAL",
        Code::Unavailable => "UNAVAILABLE",
        Code::DataLoss => "DATA_LOSS",
        Code::Unauthenticated => "UNAUTHENTICATED",
    }
}

fn stream_failure(address: &str, s: &Status) -> Failure {
    let why = if s.message().is_empty() { format!("{:?}", s.code()) } else { s.message().to_string() };
    // A status made from a transport error (the connection reset, the peer gone) carries that
    // error as its source; a server's own status does not.
    if s.code() == Code::Unknown && std::error::Error::source(s).is_some() {
        return Failure::new(
            Code::Unavailable,
            format!("formation-server at {address}: the connection was lost ({why})"),
        );
    }
    Failure::new(s.code(), format!("formation-server at {address}: {why}"))
}

/// A message as the chunks it arrived in (most often one): slices of the received HTTP/2
/// DATA frames, never copied into one buffer.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Chunks(Vec<Bytes>);

impl Chunks {
    /// Bytes of the message.
    pub fn len(&self) -> usize {
        self.0.iter().map(|c| c.len()).sum()
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// The chunks.
    pub fn parts(&self) -> &[Bytes] {
        &self.0
    }
    /// The message in one buffer: its chunk when there is one, else a copy (for the small
    /// replies that prost decodes).
    pub fn contiguous(&self) -> Bytes {
        match self.0.as_slice() {
            [] => Bytes::new(),
            [one] => one.clone(),
            _ => self.cursor().to_vec().into(),
        }
    }
    fn cursor(&self) -> Cur<'_> {
        Cur { parts: &self.0, i: 0, off: 0, left: self.len() }
    }
}

impl From<Bytes> for Chunks {
    fn from(b: Bytes) -> Self {
        Chunks(vec![b])
    }
}

impl From<Vec<Bytes>> for Chunks {
    fn from(parts: Vec<Bytes>) -> Self {
        Chunks(parts)
    }
}

fn malformed(what: &str) -> ClientError {
    ClientError::Lost(Failure::new(Code::DataLoss, format!("a malformed reply from the server ({what})")))
}

/// A protobuf wire reader over `left` bytes of a message's chunks, from chunk `i`, offset `off`.
#[derive(Clone, Copy)]
struct Cur<'a> {
    parts: &'a [Bytes],
    i: usize,
    off: usize,
    left: usize,
}

impl<'a> Cur<'a> {
    fn done(&self) -> bool {
        self.left == 0
    }
    fn byte(&mut self) -> Result<u8> {
        if self.left == 0 {
            return Err(malformed("a truncated field"));
        }
        loop {
            let c = self.parts.get(self.i).ok_or_else(|| malformed("a truncated field"))?;
            if let Some(&b) = c.get(self.off) {
                self.off += 1;
                self.left -= 1;
                return Ok(b);
            }
            self.i += 1;
            self.off = 0;
        }
    }
    fn varint(&mut self) -> Result<u64> {
        let mut x = 0u64;
        for i in 0..10 {
            let b = self.byte()?;
            x |= u64::from(b & 0x7f) << (7 * i);
            if b < 0x80 {
                return Ok(x);
            }
        }
        Err(malformed("a varint over 10 bytes"))
    }
    /// (field number, wire type).
    fn key(&mut self) -> Result<(u64, u8)> {
        let k = self.varint()?;
        Ok((k >> 3, (k & 7) as u8))
    }
    /// Moves `n` bytes on (`n` <= `left`).
    fn advance(&mut self, mut n: usize) {
        self.left -= n;
        while n > 0 {
            let avail = self.parts.get(self.i).map_or(0, |c| c.len() - self.off.min(c.len()));
            if n < avail {
                self.off += n;
                return;
            }
            n -= avail;
            self.i += 1;
            self.off = 0;
        }
    }
    /// The next `n` bytes as a reader of their own; this one moves past them.
    fn take(&mut self, n: usize) -> Result<Cur<'a>> {
        if n > self.left {
            return Err(malformed("a field longer than its message"));
        }
        let sub = Cur { left: n, ..*self };
        self.advance(n);
        Ok(sub)
    }
    fn bytes(&mut self) -> Result<Cur<'a>> {
        let n = usize::try_from(self.varint()?).map_err(|_| malformed("a huge length"))?;
        self.take(n)
    }
    fn skip(&mut self, wire: u8) -> Result<()> {
        match wire {
            0 => self.varint().map(|_| ()),
            1 => self.take(8).map(|_| ()),
            2 => self.bytes().map(|_| ()),
            5 => self.take(4).map(|_| ()),
            _ => Err(malformed("an unknown wire type")),
        }
    }
    /// The bytes left, chunk by chunk: (chunk index, range in it).
    fn pieces(self) -> impl Iterator<Item = (usize, std::ops::Range<usize>)> + 'a {
        let (parts, mut i, mut off, mut left) = (self.parts, self.i, self.off, self.left);
        std::iter::from_fn(move || {
            while left > 0 {
                let c = parts.get(i)?;
                let (from, n) = (off.min(c.len()), (c.len() - off.min(c.len())).min(left));
                i += 1;
                off = 0;
                if n > 0 {
                    left -= n;
                    return Some((i - 1, from..from + n));
                }
            }
            None
        })
    }
    /// The bytes left as chunks: slices of the received ones.
    fn chunks(self) -> Chunks {
        let parts = self.parts;
        Chunks(self.pieces().map(|(i, r)| parts[i].slice(r)).collect())
    }
    /// The bytes left, copied into one buffer.
    fn to_vec(self) -> Vec<u8> {
        let parts = self.parts;
        let mut out = Vec::with_capacity(self.left);
        for (i, r) in self.pieces() {
            out.extend_from_slice(&parts[i][r]);
        }
        out
    }
    /// Copies the bytes left into `dst` (exactly as many).
    fn copy_to(self, dst: &mut [u8]) {
        let parts = self.parts;
        let mut at = 0;
        for (i, r) in self.pieces() {
            let n = r.len();
            dst[at..at + n].copy_from_slice(&parts[i][r]);
            at += n;
        }
    }
}

/// The payload `field` of an `EnvironmentResponse` (slices of `reply`'s chunks, not a copy),
/// or its in-band error.
pub fn payload(reply: &Chunks, field: u32) -> Result<Chunks> {
    let mut w = reply.cursor();
    let mut found = None;
    while !w.done() {
        let (f, wt) = w.key()?;
        if wt != 2 {
            w.skip(wt)?;
            continue;
        }
        let body = w.bytes()?;
        if f == 16 {
            let s = crate::gen::google::rpc::Status::decode(body.to_vec().as_slice())
                .map_err(|_| malformed("an undecodable error"))?;
            return Err(ClientError::Answered(status_failure(&s)));
        }
        if f == u64::from(field) {
            found = Some(body);
        }
    }
    found.map(Cur::chunks).ok_or_else(|| malformed(&format!("no field {field} in the EnvironmentResponse")))
}

/// An in-band `google.rpc.Status`, with the core's error kind when a detail names one.
pub fn status_failure(s: &crate::gen::google::rpc::Status) -> Failure {
    let kind = s.details.iter().filter(|d| d.type_url == KIND_TYPE_URL).find_map(|d| {
        let value = Chunks::from(Bytes::copy_from_slice(&d.value));
        let mut w = value.cursor();
        while !w.done() {
            let (f, wt) = w.key().ok()?;
            if f == 1 && wt == 2 {
                let name = w.bytes().ok()?.to_vec();
                return std::str::from_utf8(&name).ok().and_then(formation_core::Kind::from_name);
            }
            w.skip(wt).ok()?;
        }
        None
    });
    Failure { code: Code::from_i32(s.code), message: s.message.clone(), kind }
}

/// Where an observation goes: a slice of the caller's buffer of its dtype.
pub enum Dest<'a> {
    F32(&'a mut [f32]),
    F64(&'a mut [f64]),
    Bool(&'a mut [bool]),
    U32(&'a mut [u32]),
}

impl Dest<'_> {
    fn len(&self) -> usize {
        match self {
            Dest::F32(d) => d.len(),
            Dest::F64(d) => d.len(),
            Dest::Bool(d) => d.len(),
            Dest::U32(d) => d.len(),
        }
    }
    /// The `Tensor` payload field of this dtype.
    fn field(&self) -> u64 {
        match self {
            Dest::F32(_) => 1,
            Dest::F64(_) => 2,
            Dest::U32(_) => 7,
            Dest::Bool(_) => 9,
        }
    }

    /// Copies an `XArray` message's values (packed, in one or more runs, or one by one).
    fn fill(&mut self, name: &str, array: Cur<'_>) -> Result<()> {
        let want = self.len();
        let mut at = 0usize;
        let mut w = array;
        let short = || malformed(&format!("observation {name}: more values than its {want}"));
        while !w.done() {
            let (f, wt) = w.key()?;
            if f != 1 {
                w.skip(wt)?;
                continue;
            }
            match (&mut *self, wt) {
                (Dest::F32(d), 2) => at = copy_fixed(d, at, w.bytes()?).ok_or_else(short)?,
                (Dest::F64(d), 2) => at = copy_fixed(d, at, w.bytes()?).ok_or_else(short)?,
                (Dest::F32(d), 5) => {
                    let v = f32::from_le_bytes(w.take(4)?.to_vec().try_into().unwrap_or_default());
                    *d.get_mut(at).ok_or_else(short)? = v;
                    at += 1;
                }
                (Dest::F64(d), 1) => {
                    let v = f64::from_le_bytes(w.take(8)?.to_vec().try_into().unwrap_or_default());
                    *d.get_mut(at).ok_or_else(short)? = v;
                    at += 1;
                }
                (Dest::Bool(d), 2) => at = copy_bools(d, at, w.bytes()?)?.ok_or_else(short)?,
                (Dest::U32(d), 2) => {
                    let mut p = w.bytes()?;
                    while !p.done() {
                        *d.get_mut(at).ok_or_else(short)? = p.varint()? as u32;
                        at += 1;
                    }
                }
                (Dest::Bool(d), 0) => {
                    *d.get_mut(at).ok_or_else(short)? = w.varint()? != 0;
                    at += 1;
                }
                (Dest::U32(d), 0) => {
                    *d.get_mut(at).ok_or_else(short)? = w.varint()? as u32;
                    at += 1;
                }
                _ => return Err(malformed(&format!("observation {name}: a value of the wrong wire type"))),
            }
        }
        if at != want {
            return Err(malformed(&format!("observation {name}: {at} values, expected {want}")));
        }
        Ok(())
    }
}

/// Copies packed little-endian values into `d` from `at`, chunk by chunk; the new position, or
/// None if they do not fit (or are not whole values).
fn copy_fixed<T: bytemuck::Pod>(d: &mut [T], at: usize, raw: Cur<'_>) -> Option<usize> {
    let size = std::mem::size_of::<T>();
    if !raw.left.is_multiple_of(size) {
        return None;
    }
    let n = raw.left / size;
    let dst = d.get_mut(at..at.checked_add(n)?)?;
    if cfg!(target_endian = "little") {
        raw.copy_to(bytemuck::cast_slice_mut::<T, u8>(dst));
    } else {
        for (x, c) in dst.iter_mut().zip(raw.to_vec().chunks_exact(size)) {
            let mut b: Vec<u8> = c.to_vec();
            b.reverse();
            *x = bytemuck::pod_read_unaligned(&b);
        }
    }
    Some(at + n)
}

/// Packed bools into `d` from `at`: runs of one-byte varints (what any encoder writes for a
/// bool) chunk by chunk, a longer varint parsed in full. The new position, or None if they do
/// not fit.
fn copy_bools(d: &mut [bool], mut at: usize, mut raw: Cur<'_>) -> Result<Option<usize>> {
    let parts = raw.parts;
    let mut fast = 0;
    for (i, r) in raw.pieces() {
        let bytes = &parts[i][r];
        let run = bytes.iter().position(|&b| b >= 0x80).unwrap_or(bytes.len());
        let Some(dst) = at.checked_add(run).and_then(|end| d.get_mut(at..end)) else { return Ok(None) };
        for (x, &b) in dst.iter_mut().zip(bytes) {
            *x = b != 0;
        }
        at += run;
        fast += run;
        if run < bytes.len() {
            break;
        }
    }
    raw.advance(fast);
    while !raw.done() {
        let v = raw.varint()?;
        let Some(x) = d.get_mut(at) else { return Ok(None) };
        *x = v != 0;
        at += 1;
    }
    Ok(Some(at))
}

/// One observation a step reply must carry, and where it goes.
pub struct Target<'a> {
    pub uid: u64,
    pub name: &'a str,
    pub dest: Dest<'a>,
}

/// Decodes a `StepResponse` (the payload's chunks) into `targets`; returns its state. Every
/// target must be in the reply, with its dtype and its number of values.
pub fn decode_step(step: &Chunks, targets: &mut [Target<'_>]) -> Result<i32> {
    let mut state = 0i32;
    let mut filled = 0usize;
    let mut w = step.cursor();
    while !w.done() {
        let (f, wt) = w.key()?;
        match (f, wt) {
            (1, 0) => state = w.varint()? as i32,
            (2, 2) => {
                let mut e = w.bytes()?;
                let (mut uid, mut tensor) = (0u64, None);
                while !e.done() {
                    match e.key()? {
                        (1, 0) => uid = e.varint()?,
                        (2, 2) => tensor = Some(e.bytes()?),
                        (_, wt) => e.skip(wt)?,
                    }
                }
                let Some(t) = targets.iter_mut().find(|t| t.uid == uid) else { continue };
                decode_tensor(t, tensor.unwrap_or(Cur { parts: &[], i: 0, off: 0, left: 0 }))?;
                filled += 1;
            }
            (_, wt) => w.skip(wt)?,
        }
    }
    if filled < targets.len() {
        return Err(malformed(&format!("{} of {} requested observations", filled, targets.len())));
    }
    Ok(state)
}

fn decode_tensor(t: &mut Target<'_>, tensor: Cur<'_>) -> Result<()> {
    let mut w = tensor;
    let mut seen = false;
    while !w.done() {
        let (f, wt) = w.key()?;
        if (1..=11).contains(&f) {
            if f != t.dest.field() || wt != 2 {
                return Err(malformed(&format!("observation {}: another dtype than its spec's", t.name)));
            }
            let name = t.name;
            t.dest.fill(name, w.bytes()?)?;
            seen = true;
        } else {
            w.skip(wt)?;
        }
    }
    if !seen && t.dest.len() > 0 {
        return Err(malformed(&format!("observation {}: no values", t.name)));
    }
    Ok(())
}

/// A setting or reset value as a `Tensor`.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    Int(i64),
    Float(f64),
    Bool(bool),
    Str(String),
    Ints(Vec<i64>),
    Floats(Vec<f64>),
    Uints(Vec<u64>),
    Bools(Vec<bool>),
}

impl Value {
    pub fn tensor(&self) -> pb::Tensor {
        use pb::tensor::{BoolArray, DoubleArray, Int64Array, Payload as P, StringArray, Uint64Array};
        let (payload, shape) = match self {
            Value::Int(v) => (P::Int64s(Int64Array { array: vec![*v] }), vec![]),
            Value::Float(v) => (P::Doubles(DoubleArray { array: vec![*v] }), vec![]),
            Value::Bool(v) => (P::Bools(BoolArray { array: vec![*v] }), vec![]),
            Value::Str(v) => (P::Strings(StringArray { array: vec![v.clone()] }), vec![]),
            Value::Ints(v) => (P::Int64s(Int64Array { array: v.clone() }), vec![v.len() as i32]),
            Value::Floats(v) => (P::Doubles(DoubleArray { array: v.clone() }), vec![v.len() as i32]),
            Value::Uints(v) => (P::Uint64s(Uint64Array { array: v.clone() }), vec![v.len() as i32]),
            Value::Bools(v) => (P::Bools(BoolArray { array: v.clone() }), vec![v.len() as i32]),
        };
        pb::Tensor { payload: Some(payload), shape }
    }
}

/// A world this connection created and joined.
pub struct RemoteWorld {
    conn: Connection,
    pub world_name: String,
    /// The core's EnvSpec (JSON), the resolved scenario or family (JSON).
    pub spec_json: String,
    pub scenario_json: String,
    /// B of a batched world, None for a single env.
    pub num_envs: Option<usize>,
    /// Observation uid by name.
    pub uids: HashMap<String, u64>,
    action_shape: Vec<usize>,
    bounds: (f32, f32),
    closed: bool,
}

impl RemoteWorld {
    /// Connects, creates a world with `settings` and joins it.
    pub async fn create(address: &str, opts: &ConnectOptions, settings: &[(String, Value)]) -> Result<RemoteWorld> {
        let mut conn = Connection::open(address, opts).await?;
        let settings = settings.iter().map(|(k, v)| (k.clone(), v.tensor())).collect();
        let body = conn.exchange(Req::CreateWorld(pb::CreateWorldRequest { settings }), 1).await?;
        let world_name = pb::CreateWorldResponse::decode(body).map_err(|_| malformed("CreateWorld"))?.world_name;
        let body = conn
            .exchange(
                Req::JoinWorld(pb::JoinWorldRequest { world_name: world_name.clone(), settings: HashMap::new() }),
                2,
            )
            .await?;
        let specs = pb::JoinWorldResponse::decode(body).map_err(|_| malformed("JoinWorld"))?.specs.unwrap_or_default();
        let uids = specs.observations.iter().map(|(&uid, s)| (s.name.clone(), uid)).collect();
        let action = specs.actions.get(&1).ok_or_else(|| malformed("no action uid 1 in the specs"))?;
        let action_shape = action
            .shape
            .iter()
            .map(|&d| usize::try_from(d).map_err(|_| malformed("a variable dimension in the action spec")))
            .collect::<Result<Vec<usize>>>()?;
        let mut world = RemoteWorld {
            conn,
            world_name,
            spec_json: String::new(),
            scenario_json: String::new(),
            num_envs: None,
            uids,
            action_shape,
            bounds: (-1.0, 1.0),
            closed: false,
        };
        world.spec_json = world.read_string("spec").await?;
        world.scenario_json = world.read_string("scenario").await?;
        let b = world.read_int("num_envs").await?;
        world.num_envs = (b > 0).then_some(b as usize);
        let spec: serde_json::Value =
            serde_json::from_str(&world.spec_json).map_err(|_| malformed("the spec property is not JSON"))?;
        let bound = |k: &str, d: f32| spec["action"][k].as_f64().map_or(d, |x| x as f32);
        world.bounds = (bound("low", -1.0), bound("high", 1.0));
        Ok(world)
    }

    /// The server's address.
    pub fn address(&self) -> &str {
        self.conn.address()
    }

    async fn read(&mut self, key: &str) -> Result<pb::Tensor> {
        let req = props::PropertyRequest {
            payload: Some(props::property_request::Payload::ReadProperty(props::ReadPropertyRequest {
                key: key.to_string(),
            })),
        };
        let any = prost_types::Any { type_url: PROPERTY_REQUEST.into(), value: req.encode_to_vec() };
        let body = self.conn.exchange(Req::Extension(any), 15).await?;
        let any = prost_types::Any::decode(body).map_err(|_| malformed("a property reply"))?;
        let resp = props::PropertyResponse::decode(any.value.as_slice()).map_err(|_| malformed("a property reply"))?;
        match resp.payload {
            Some(props::property_response::Payload::ReadProperty(r)) => Ok(r.value.unwrap_or_default()),
            _ => Err(malformed("a property reply without a value")),
        }
    }

    async fn read_string(&mut self, key: &str) -> Result<String> {
        match self.read(key).await?.payload {
            Some(pb::tensor::Payload::Strings(s)) if s.array.len() == 1 => Ok(s.array[0].clone()),
            _ => Err(malformed(&format!("property {key} is not a string"))),
        }
    }

    async fn read_int(&mut self, key: &str) -> Result<i64> {
        match self.read(key).await?.payload {
            Some(pb::tensor::Payload::Int64s(s)) if s.array.len() == 1 => Ok(s.array[0]),
            _ => Err(malformed(&format!("property {key} is not an integer"))),
        }
    }

    /// Sends a reset (env b seeded `seeds[b]`, where `mask`) and the step that returns its
    /// observations; [`RemoteWorld::recv_reset`] takes both replies.
    pub fn send_reset(&mut self, seeds: Option<&[u64]>, mask: Option<&[bool]>, requested: &[u64]) -> Result<()> {
        let mut settings = HashMap::new();
        if let Some(s) = seeds {
            let v = match self.num_envs {
                None => pb::Tensor {
                    payload: Some(pb::tensor::Payload::Uint64s(pb::tensor::Uint64Array { array: s.to_vec() })),
                    shape: vec![],
                },
                Some(_) => Value::Uints(s.to_vec()).tensor(),
            };
            settings.insert("seed".to_string(), v);
        }
        if let Some(m) = mask {
            settings.insert("mask".to_string(), Value::Bools(m.to_vec()).tensor());
        }
        let reset = pb::EnvironmentRequest { payload: Some(Req::Reset(pb::ResetRequest { settings })) };
        self.conn.send(frame(&reset))?;
        self.conn.send(crate::tensor::wire::step_request(&[], None, requested).into())
    }

    /// The replies to [`RemoteWorld::send_reset`]: the observations' step, as its chunks.
    pub async fn recv_reset(&mut self, deadline: Instant) -> Result<Chunks> {
        let reset = self.conn.recv(deadline).await?;
        let step = self.conn.recv(deadline).await?;
        payload(&reset, 4)?;
        payload(&step, 3)
    }

    /// Sends a step with `actions` (this world's envs x k x 2), clipped to the action box and
    /// sent as the action spec's FLOAT, as the in-process env clips.
    pub fn send_step(&mut self, actions: &[f64], requested: &[u64], scratch: &mut Vec<f32>) -> Result<()> {
        let (lo, hi) = self.bounds;
        scratch.clear();
        scratch.extend(actions.iter().map(|&a| (a as f32).clamp(lo, hi)));
        let request = crate::tensor::wire::step_request(&self.action_shape, Some(scratch), requested);
        self.conn.send(request.into())
    }

    /// The reply to a step, as the `StepResponse`'s chunks.
    pub async fn recv_step(&mut self, deadline: Instant) -> Result<Chunks> {
        let reply = self.conn.recv(deadline).await?;
        payload(&reply, 3)
    }

    /// The deadline of replies to requests sent now.
    pub fn deadline(&self) -> Instant {
        self.conn.deadline()
    }

    /// See [`Connection::flush`].
    pub async fn flush(&mut self) {
        self.conn.flush().await
    }

    /// Leaves and destroys the world; errors are the caller's to ignore (the server frees a
    /// gone client's worlds anyway).
    pub async fn close(&mut self) -> Result<()> {
        if std::mem::replace(&mut self.closed, true) {
            return Ok(());
        }
        self.conn.exchange(Req::LeaveWorld(pb::LeaveWorldRequest {}), 6).await?;
        let name = self.world_name.clone();
        self.conn.exchange(Req::DestroyWorld(pb::DestroyWorldRequest { world_name: name }), 7).await.map(|_| ())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tensor::wire;

    #[test]
    fn step_replies_decode_into_buffers_packed_or_not() {
        // What the server writes.
        let mut raw = vec![];
        wire::observation::<f32>(1, &[2, 2], &[1.0, -2.5, 3.0, f32::MIN_POSITIVE], &mut raw);
        wire::observation::<bool>(4, &[3], &[true, false, true], &mut raw);
        wire::observation::<u32>(7, &[], &[300], &mut raw);
        wire::observation::<f64>(9, &[2], &[0.1, -1e300], &mut raw);
        let reply = wire::step_response(2, &raw);
        let step = payload(&Chunks::from(Bytes::from(reply)), 3).unwrap();
        let (mut a, mut b, mut c, mut d) = ([0f32; 4], [false; 3], [0u32; 1], [0f64; 2]);
        let mut targets = [
            Target { uid: 9, name: "d", dest: Dest::F64(&mut d) },
            Target { uid: 1, name: "a", dest: Dest::F32(&mut a) },
            Target { uid: 4, name: "b", dest: Dest::Bool(&mut b) },
            Target { uid: 7, name: "c", dest: Dest::U32(&mut c) },
        ];
        assert_eq!(decode_step(&step, &mut targets).unwrap(), 2);
        assert_eq!((a, b, c, d), ([1.0, -2.5, 3.0, f32::MIN_POSITIVE], [true, false, true], [300], [0.1, -1e300]));

        // Unpacked values, as another encoder may write them, in a prost-built reply.
        let mut arr = vec![];
        for x in [0.5f32, 7.0] {
            arr.push(0x0d); // field 1, fixed32
            arr.extend_from_slice(&x.to_le_bytes());
        }
        let mut tensor = vec![0x0a];
        wire::varint(arr.len() as u64, &mut tensor);
        tensor.extend_from_slice(&arr);
        let mut entry = vec![0x08, 5, 0x12];
        wire::varint(tensor.len() as u64, &mut entry);
        entry.extend_from_slice(&tensor);
        let mut step = vec![0x12];
        wire::varint(entry.len() as u64, &mut step);
        step.extend_from_slice(&entry);
        let mut e = [0f32; 2];
        decode_step(&Chunks::from(Bytes::from(step)), &mut [Target { uid: 5, name: "e", dest: Dest::F32(&mut e) }])
            .unwrap();
        assert_eq!(e, [0.5, 7.0]);
    }

    /// `bytes` cut at `cuts` into chunks.
    fn cut(bytes: &[u8], cuts: &[usize]) -> Vec<Bytes> {
        let mut parts = vec![];
        let mut from = 0;
        for &c in cuts.iter().chain([&bytes.len()]) {
            parts.push(Bytes::copy_from_slice(&bytes[from..c]));
            from = c;
        }
        parts
    }

    #[test]
    fn replies_decode_alike_however_they_are_cut_into_chunks() {
        let mut raw = vec![];
        let floats: Vec<f32> = (0..9).map(|i| i as f32 * 0.25 - 1.0).collect();
        wire::observation::<f32>(1, &[3, 3], &floats, &mut raw);
        wire::observation::<bool>(2, &[4], &[true, false, false, true], &mut raw);
        wire::observation::<u32>(3, &[2], &[7, 70000], &mut raw);
        wire::observation::<f64>(4, &[3], &[0.1, -2.0, 1e-300], &mut raw);
        let reply = wire::step_response(1, &raw);
        let decode = |chunks: Chunks| {
            let (mut a, mut b, mut c, mut d) = ([0f32; 9], [false; 4], [0u32; 2], [0f64; 3]);
            let step = payload(&chunks, 3).unwrap();
            let mut targets = [
                Target { uid: 1, name: "a", dest: Dest::F32(&mut a) },
                Target { uid: 2, name: "b", dest: Dest::Bool(&mut b) },
                Target { uid: 3, name: "c", dest: Dest::U32(&mut c) },
                Target { uid: 4, name: "d", dest: Dest::F64(&mut d) },
            ];
            assert_eq!(decode_step(&step, &mut targets).unwrap(), 1);
            (a.to_vec(), b.to_vec(), c.to_vec(), d.to_vec())
        };
        let whole = decode(Chunks::from(Bytes::from(reply.clone())));
        assert_eq!(whole, (floats.clone(), vec![true, false, false, true], vec![7, 70000], vec![0.1, -2.0, 1e-300]));
        // Every cut in two, pairs of cuts (an f32 or f64 split across chunks, a varint split),
        // and empty chunks.
        for i in 0..=reply.len() {
            assert_eq!(decode(Chunks::from(cut(&reply, &[i]))), whole, "cut at {i}");
            for j in (i..=reply.len()).step_by(3) {
                assert_eq!(decode(Chunks::from(cut(&reply, &[i, j]))), whole, "cuts at {i}, {j}");
            }
        }
        // One byte per chunk.
        let bytes: Vec<usize> = (1..reply.len()).collect();
        assert_eq!(decode(Chunks::from(cut(&reply, &bytes))), whole);
    }

    #[test]
    fn frames_are_cut_from_chunks_at_their_prefixes() {
        let messages: Vec<Vec<u8>> = vec![vec![1, 2, 3], vec![], (0..=255).collect(), vec![9; 40]];
        let mut stream = vec![];
        for m in &messages {
            stream.push(0);
            stream.extend_from_slice(&(m.len() as u32).to_be_bytes());
            stream.extend_from_slice(m);
        }
        for step in [1, 2, 3, 5, 7, 64, stream.len()] {
            let mut framer = Framer::default();
            let mut got = vec![];
            for piece in stream.chunks(step) {
                framer.push(Bytes::copy_from_slice(piece));
                while let Some(m) = framer.next(1000).unwrap() {
                    got.push(m.contiguous().to_vec());
                }
            }
            assert_eq!(got, messages, "chunks of {step}");
            assert_eq!(framer.buffered, 0);
        }
        // A message over the limit is refused from its prefix alone; so is a compressed one.
        let mut framer = Framer::default();
        framer.push(Bytes::from_static(&[0, 0, 1, 0, 0, 1]));
        assert_eq!(framer.next(1000).err(), Some(FrameError::TooLarge(65536)));
        let mut framer = Framer::default();
        framer.push(Bytes::from_static(&[1, 0, 0, 0, 1, 7]));
        assert_eq!(framer.next(1000).err(), Some(FrameError::Compressed));
    }

    #[test]
    fn wrong_replies_are_errors_not_panics() {
        let mut raw = vec![];
        wire::observation::<f32>(1, &[3], &[1.0, 2.0, 3.0], &mut raw);
        let step = payload(&Chunks::from(Bytes::from(wire::step_response(1, &raw))), 3).unwrap();
        // Too few slots, a different dtype, a missing observation, truncated bytes.
        let mut two = [0f32; 2];
        assert!(decode_step(&step, &mut [Target { uid: 1, name: "a", dest: Dest::F32(&mut two) }]).is_err());
        let mut four = [0f32; 4];
        assert!(decode_step(&step, &mut [Target { uid: 1, name: "a", dest: Dest::F32(&mut four) }]).is_err());
        let mut f64s = [0f64; 3];
        assert!(decode_step(&step, &mut [Target { uid: 1, name: "a", dest: Dest::F64(&mut f64s) }]).is_err());
        let mut other = [0f32; 3];
        assert!(decode_step(&step, &mut [Target { uid: 2, name: "b", dest: Dest::F32(&mut other) }]).is_err());
        let whole = step.contiguous();
        for cut in 1..whole.len() {
            let mut three = [0f32; 3];
            let short = Chunks::from(whole.slice(..cut));
            let r = decode_step(&short, &mut [Target { uid: 1, name: "a", dest: Dest::F32(&mut three) }]);
            assert!(r.is_err(), "cut at {cut}");
        }
    }

    #[test]
    fn in_band_errors_keep_code_message_and_kind() {
        let f = Failure::core(&formation_core::Error::Action { path: "agent_0".into(), message: "bad".into() });
        let reply = pb::EnvironmentResponse { payload: Some(pb::environment_response::Payload::Error(f.to_status())) }
            .encode_to_vec();
        assert_eq!(payload(&Chunks::from(Bytes::from(reply)), 3), Err(ClientError::Answered(f)));
        let plain = Failure::not_found("world \"x\" does not exist");
        let reply =
            pb::EnvironmentResponse { payload: Some(pb::environment_response::Payload::Error(plain.to_status())) }
                .encode_to_vec();
        assert_eq!(payload(&Chunks::from(Bytes::from(reply)), 3), Err(ClientError::Answered(plain)));
    }
}
