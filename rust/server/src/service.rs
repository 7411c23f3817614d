//! The gRPC face: one bidirectional `Process` stream per connection.
//!
//! Each stream gets a [`Session`], answered request by request on the task that serves the
//! stream ([`SessionStream`]); a batch step blocks on rayon inside `block_in_place`.
//!
//! The `Process` method is served by [`ProcessServer`] rather than the generated
//! `EnvironmentServer`: the same route and codec settings, but its replies are bytes that the
//! session wrote (a step's observations straight from the env's buffers), which the codec
//! copies once instead of encoding every value of every tensor again.

use std::convert::Infallible;
use std::pin::Pin;
use std::sync::Arc;

use prost::bytes::{Buf, BufMut};
use tokio::sync::watch;
use tokio_stream::wrappers::WatchStream;
use tokio_stream::Stream;
use tonic::codegen::{http, Body, BoxFuture, Context, Poll, Service, StdError};
use tonic::{Request, Response, Status, Streaming};

use crate::gen::dm_env_rpc::v1::EnvironmentRequest;
use crate::session::{Registry, Session};

/// An `EnvironmentResponse` already in wire bytes (`bytes[start..]`); "encoding" it copies them.
/// Shared with the session, which writes the next step's reply into the same buffer once the
/// codec has let go of it (a fresh megabyte buffer per step costs a page fault per 4 KiB).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Encoded {
    pub bytes: Arc<Vec<u8>>,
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
        self.bytes = Arc::default();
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
    type ResponseStream = SessionStream;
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

/// The dm_env_rpc `Environment` service.
pub struct EnvService {
    pub registry: Arc<Registry>,
    pub shutdown: watch::Receiver<bool>,
}

/// A request over the decode limit is a resource limit, whatever code the codec chose.
fn stream_error(status: Status) -> Status {
    if status.message().contains("too large") {
        Status::resource_exhausted(status.message().to_string())
    } else {
        status
    }
}

/// One connection's replies: each is answered when the transport asks for the next, on the
/// task that serves the stream, so a request costs no thread hand-off (on a 2-core VM a
/// wake-up of an idle thread costs 50-100 us, more than a single-env step). A step that takes
/// milliseconds (a batched world, creating one) runs in `block_in_place`, which moves this
/// worker's other tasks to another thread first. The transport only asks for a reply when the
/// client has room for it, so a client that pipelines or stops reading is held back by HTTP/2
/// flow control instead of growing the server's memory; replies keep the requests' order.
/// Dropping the stream (the client is gone) drops the session, which frees its worlds.
pub struct SessionStream {
    inbound: Streaming<EnvironmentRequest>,
    session: Session,
    shutdown: WatchStream<bool>,
    done: bool,
}

impl Stream for SessionStream {
    type Item = Result<Encoded, Status>;

    fn poll_next(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Self::Item>> {
        let this = &mut *self;
        if this.done {
            return Poll::Ready(None);
        }
        // Registers for the stop signal too; its first item is the current value.
        while let Poll::Ready(stop) = Pin::new(&mut this.shutdown).poll_next(cx) {
            if stop != Some(false) {
                this.done = true;
                return Poll::Ready(Some(Err(Status::unavailable("the server is shutting down"))));
            }
        }
        match Pin::new(&mut this.inbound).poll_next(cx) {
            Poll::Pending => Poll::Pending,
            Poll::Ready(None) => {
                this.done = true;
                Poll::Ready(None)
            }
            Poll::Ready(Some(Err(status))) => {
                this.done = true;
                Poll::Ready(Some(Err(stream_error(status))))
            }
            Poll::Ready(Some(Ok(req))) => {
                let session = &mut this.session;
                let (bytes, start) = if session.is_light(&req) {
                    session.handle_encoded(req)
                } else {
                    tokio::task::block_in_place(|| session.handle_encoded(req))
                };
                Poll::Ready(Some(Ok(Encoded { bytes, start })))
            }
        }
    }
}

impl EnvService {
    /// One connection's stream.
    pub async fn process(
        &self,
        request: Request<Streaming<EnvironmentRequest>>,
    ) -> Result<Response<SessionStream>, Status> {
        let guard = self.registry.connect().map_err(|f| f.to_grpc())?;
        Ok(Response::new(SessionStream {
            inbound: request.into_inner(),
            session: Session::new(self.registry.clone(), guard),
            shutdown: WatchStream::new(self.shutdown.clone()),
            done: false,
        }))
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
