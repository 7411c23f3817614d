//! The gRPC face: one bidirectional `Process` stream per connection.
//!
//! Each stream gets a [`Session`] that runs on tokio's blocking pool (a step blocks, and a
//! batch step blocks on rayon), fed by a small task that reads the request stream. Both
//! channels are bounded, so a client that pipelines or stops reading is held back by HTTP/2
//! flow control instead of growing the server's memory. Replies keep the requests' order.
//!
//! The `Process` method is served by [`ProcessServer`] rather than the generated
//! `EnvironmentServer`: the same route and codec settings, but its replies are bytes that the
//! session wrote (a step's observations straight from the env's buffers), which the codec
//! copies once instead of encoding every value of every tensor again.

use std::convert::Infallible;
use std::sync::Arc;

use prost::bytes::{Buf, BufMut};
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tonic::codegen::{http, Body, BoxFuture, Context, Poll, Service, StdError};
use tonic::{Request, Response, Status, Streaming};

use crate::gen::dm_env_rpc::v1::EnvironmentRequest;
use crate::session::{Registry, Session};

/// An `EnvironmentResponse` already in wire bytes (`bytes[start..]`); "encoding" it copies them.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Encoded {
    pub bytes: Vec<u8>,
    pub start: usize,
}

impl prost::Message for Encoded {
    fn encode_raw(&self, buf: &mut impl BufMut) {
        buf.put_slice(&self.bytes[self.start..]);
    }
    fn merge_field(
        &mut self,
        tag: u32,
        wire_type: prost::encoding::WireType,
        buf: &mut impl Buf,
        ctx: prost::encoding::DecodeContext,
    ) -> Result<(), prost::DecodeError> {
        // Never decoded (replies only go out); a decode skips what it gets.
        prost::encoding::skip_field(wire_type, tag, buf, ctx)
    }
    fn encoded_len(&self) -> usize {
        self.bytes.len() - self.start
    }
    fn clear(&mut self) {
        self.bytes.clear();
        self.start = 0;
    }
}

/// The route of the one method, `Process`.
const PROCESS_PATH: &str = "/dm_env_rpc.v1.Environment/Process";

/// The dm_env_rpc `Environment` service as a tower service (see the module doc).
#[derive(Clone)]
pub struct ProcessServer {
    inner: Arc<EnvService>,
    max_message_bytes: usize,
}

impl ProcessServer {
    pub fn new(inner: EnvService, max_message_bytes: usize) -> Self {
        ProcessServer { inner: Arc::new(inner), max_message_bytes }
    }
}

impl tonic::server::NamedService for ProcessServer {
    const NAME: &'static str = "dm_env_rpc.v1.Environment";
}

struct ProcessSvc(Arc<EnvService>);

impl tonic::server::StreamingService<EnvironmentRequest> for ProcessSvc {
    type Response = Encoded;
    type ResponseStream = ReceiverStream<Result<Encoded, Status>>;
    type Future = BoxFuture<Response<Self::ResponseStream>, Status>;
    fn call(&mut self, request: Request<Streaming<EnvironmentRequest>>) -> Self::Future {
        let inner = self.0.clone();
        Box::pin(async move { inner.process(request).await })
    }
}

impl<B> Service<http::Request<B>> for ProcessServer
where
    B: Body + Send + 'static,
    B::Error: Into<StdError> + Send + 'static,
{
    type Response = http::Response<tonic::body::Body>;
    type Error = Infallible;
    type Future = BoxFuture<Self::Response, Self::Error>;

    fn poll_ready(&mut self, _cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        Poll::Ready(Ok(()))
    }

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        if req.uri().path() != PROCESS_PATH {
            return Box::pin(async move {
                let mut response = http::Response::new(tonic::body::Body::default());
                let headers = response.headers_mut();
                headers.insert(Status::GRPC_STATUS, (tonic::Code::Unimplemented as i32).into());
                headers.insert(http::header::CONTENT_TYPE, tonic::metadata::GRPC_CONTENT_TYPE);
                Ok(response)
            });
        }
        let (inner, max) = (self.inner.clone(), self.max_message_bytes);
        Box::pin(async move {
            let codec = tonic_prost::ProstCodec::<Encoded, EnvironmentRequest>::default();
            let mut grpc = tonic::server::Grpc::new(codec).apply_max_message_size_config(Some(max), Some(max));
            Ok(grpc.streaming(ProcessSvc(inner), req).await)
        })
    }
}

/// Requests read ahead of the session, per stream.
const REQUESTS_AHEAD: usize = 8;
/// Replies buffered before the session waits for the client to read, per stream.
const REPLIES_AHEAD: usize = 4;

/// The dm_env_rpc `Environment` service.
pub struct EnvService {
    pub registry: Arc<Registry>,
    pub shutdown: watch::Receiver<bool>,
}

enum Item {
    Request(EnvironmentRequest),
    /// The stream failed (undecodable bytes, a message over the limit) or the server stops.
    End(Status),
}

/// A request over the decode limit is a resource limit, whatever code the codec chose.
fn stream_error(status: Status) -> Status {
    if status.message().contains("too large") {
        Status::resource_exhausted(status.message().to_string())
    } else {
        status
    }
}

impl EnvService {
    /// One connection's stream.
    pub async fn process(
        &self,
        request: Request<Streaming<EnvironmentRequest>>,
    ) -> Result<Response<ReceiverStream<Result<Encoded, Status>>>, Status> {
        let guard = self.registry.connect().map_err(|f| f.to_grpc())?;
        let mut inbound = request.into_inner();
        let (req_tx, mut req_rx) = mpsc::channel::<Item>(REQUESTS_AHEAD);
        let (resp_tx, resp_rx) = mpsc::channel(REPLIES_AHEAD);
        let mut shutdown = self.shutdown.clone();
        tokio::spawn(async move {
            loop {
                let item = tokio::select! {
                    _ = shutdown.wait_for(|&stop| stop) => Item::End(Status::unavailable("the server is shutting down")),
                    msg = inbound.message() => match msg {
                        Ok(Some(r)) => Item::Request(r),
                        Ok(None) => break,
                        Err(status) => Item::End(stream_error(status)),
                    },
                };
                let end = matches!(item, Item::End(_));
                if req_tx.send(item).await.is_err() || end {
                    break;
                }
            }
        });
        let registry = self.registry.clone();
        tokio::task::spawn_blocking(move || {
            let mut session = Session::new(registry, guard);
            while let Some(item) = req_rx.blocking_recv() {
                match item {
                    Item::Request(r) => {
                        let (bytes, start) = session.handle_encoded(r);
                        let reply = Encoded { bytes, start };
                        if resp_tx.blocking_send(Ok(reply)).is_err() {
                            break; // the client is gone
                        }
                    }
                    Item::End(status) => {
                        let _ = resp_tx.blocking_send(Err(status));
                        break;
                    }
                }
            }
            // Dropping the session leaves and frees this connection's worlds.
            drop(session);
        });
        Ok(Response::new(ReceiverStream::new(resp_rx)))
    }
}

/// Checks `authorization: Bearer <token>` in constant time (in the token's length).
#[derive(Clone)]
pub struct TokenCheck {
    pub token: Option<Arc<[u8]>>,
}

fn same(a: &[u8], b: &[u8]) -> bool {
    // Every byte of the expected token is compared whatever the given one holds.
    let mut diff = (a.len() != b.len()) as u8;
    for (i, &x) in a.iter().enumerate() {
        diff |= x ^ b.get(i).copied().unwrap_or(!x);
    }
    diff == 0
}

impl tonic::service::Interceptor for TokenCheck {
    fn call(&mut self, req: Request<()>) -> Result<Request<()>, Status> {
        let Some(token) = &self.token else { return Ok(req) };
        let given = req.metadata().get("authorization").map(|v| v.as_bytes()).unwrap_or_default();
        let given = given.strip_prefix(b"Bearer ").unwrap_or(b"");
        if same(token, given) {
            Ok(req)
        } else {
            Err(Status::unauthenticated("missing or wrong token: send `authorization: Bearer <token>` metadata"))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::same;

    #[test]
    fn tokens_compare_whole() {
        assert!(same(b"secret", b"secret"));
        assert!(!same(b"secret", b"secreT"));
        assert!(!same(b"secret", b"secret2"));
        assert!(!same(b"secret", b"secre"));
        assert!(!same(b"secret", b""));
    }
}
