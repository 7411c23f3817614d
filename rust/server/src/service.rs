//! The gRPC face: one bidirectional `Process` stream per connection.
//!
//! Each stream gets a [`Session`], answered request by request on the task that serves the
//! stream ([`SessionStream`]); the step of a very large batch blocks on rayon inside
//! `block_in_place`.
//!
//! The `Process` method is served by [`ProcessServer`] rather than the generated
//! `EnvironmentServer`, on the same route: requests are decoded by tonic's `Streaming`, but a
//! reply goes to the transport as the bytes the session wrote, gRPC frame prefix included (a
//! step's observations straight from the env's buffers): the response body hands those bytes
//! to HTTP/2 as they are, where tonic's encoder would copy every reply once more.

use std::convert::Infallible;
use std::pin::Pin;
use std::sync::Arc;

use http_body::Frame;
use prost::bytes::{Buf, Bytes};
use prost::Message;
use tokio::sync::watch;
use tokio_stream::wrappers::WatchStream;
use tokio_stream::Stream;
use tonic::codec::{DecodeBuf, Decoder, Streaming};
use tonic::codegen::{http, Body, BoxFuture, Context, Poll, Service, StdError};
use tonic::metadata::GRPC_CONTENT_TYPE;
use tonic::Status;

use crate::gen::dm_env_rpc::v1::environment_request::Payload as Req;
use crate::gen::dm_env_rpc::v1::EnvironmentRequest;
use crate::session::{Registry, Session};
use crate::tensor;

/// The route of the one method, `Process`.
const PROCESS_PATH: &str = "/dm_env_rpc.v1.Environment/Process";

/// Bytes of the gRPC frame prefix: a compression flag and the message length (u32, big-endian).
pub const FRAME_PREFIX: usize = 5;

/// A reply's gRPC frame, `bytes[start..]`, lent to the transport without a copy: the session
/// keeps the buffer and writes the next step's reply into it once the transport has let go of
/// it (a fresh megabyte buffer per step costs a page fault per 4 KiB).
struct FrameBytes {
    bytes: Arc<Vec<u8>>,
    start: usize,
}

impl AsRef<[u8]> for FrameBytes {
    fn as_ref(&self) -> &[u8] {
        &self.bytes[self.start..]
    }
}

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
            let path = req.uri().path().to_string();
            return Box::pin(async move {
                Ok(Status::unimplemented(format!("{path}: this server serves {PROCESS_PATH} only")).into_http())
            });
        }
        // Requests are never compressed by the clients this serves; say so rather than fail later.
        let encoding = req.headers().get("grpc-encoding").map(|v| v.as_bytes().to_vec());
        if let Some(e) = encoding.filter(|e| e.as_slice() != b"identity") {
            let e = String::from_utf8_lossy(&e).into_owned();
            return Box::pin(async move {
                Ok(Status::unimplemented(format!("grpc-encoding {e:?}: this server takes uncompressed messages only"))
                    .into_http())
            });
        }
        let (inner, max) = (self.inner.clone(), self.max_message_bytes);
        Box::pin(async move {
            let decoder = RequestDecoder;
            let inbound = Streaming::new_request(decoder, req.into_body(), None, Some(max));
            let stream = match inner.process(inbound) {
                Ok(s) => s,
                Err(status) => return Ok(status.into_http()),
            };
            let mut response = http::Response::new(tonic::body::Body::new(ReplyBody { stream, max, ended: false }));
            response.headers_mut().insert(http::header::CONTENT_TYPE, GRPC_CONTENT_TYPE);
            Ok(response)
        })
    }
}

/// Requests by prost, but a step's FLOAT actions by one copy per array
/// ([`tensor::wire::decode_step_request`]): prost reads packed floats one at a time.
struct RequestDecoder;

impl Decoder for RequestDecoder {
    type Item = EnvironmentRequest;
    type Error = Status;
    fn decode(&mut self, src: &mut DecodeBuf<'_>) -> Result<Option<EnvironmentRequest>, Status> {
        // The whole message is buffered by now: this splits it off without a copy.
        let n = src.remaining();
        let bytes = src.copy_to_bytes(n);
        if let Some(step) = tensor::wire::decode_step_request(&bytes) {
            return Ok(Some(EnvironmentRequest { payload: Some(Req::Step(step)) }));
        }
        EnvironmentRequest::decode(bytes).map(Some).map_err(|e| Status::internal(e.to_string()))
    }
}

/// The response body: each reply's frame as one DATA chunk, then the trailers with the status.
struct ReplyBody {
    stream: SessionStream,
    max: usize,
    ended: bool,
}

fn trailers(status: &Status) -> Frame<Bytes> {
    let mut map = http::HeaderMap::new();
    if status.add_header(&mut map).is_err() {
        map.insert(Status::GRPC_STATUS, (status.code() as i32).into());
    }
    Frame::trailers(map)
}

impl Body for ReplyBody {
    type Data = Bytes;
    type Error = Status;

    fn poll_frame(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<Frame<Bytes>, Status>>> {
        let this = &mut *self;
        if this.ended {
            return Poll::Ready(None);
        }
        let item = match Pin::new(&mut this.stream).poll_next(cx) {
            Poll::Pending => return Poll::Pending,
            Poll::Ready(item) => item,
        };
        let status = match item {
            Some(Ok(frame)) if frame.len() - FRAME_PREFIX <= this.max => {
                return Poll::Ready(Some(Ok(Frame::data(frame))))
            }
            Some(Ok(frame)) => Status::resource_exhausted(format!(
                "a reply of {} bytes is over this server's message limit of {} bytes",
                frame.len() - FRAME_PREFIX,
                this.max
            )),
            Some(Err(status)) => status,
            None => Status::ok(""),
        };
        this.ended = true;
        Poll::Ready(Some(Ok(trailers(&status))))
    }

    fn is_end_stream(&self) -> bool {
        self.ended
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
/// longer than a few milliseconds (a very large batch, creating a world) runs in
/// `block_in_place`, which moves this worker's other tasks to another thread first. The transport only asks for a reply when the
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
    /// A reply's gRPC frame.
    type Item = Result<Bytes, Status>;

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
                Poll::Ready(Some(Ok(Bytes::from_owner(FrameBytes { bytes, start }))))
            }
        }
    }
}

impl EnvService {
    /// One connection's stream.
    pub fn process(&self, inbound: Streaming<EnvironmentRequest>) -> Result<SessionStream, Status> {
        let guard = self.registry.connect().map_err(|f| f.to_grpc())?;
        Ok(SessionStream {
            inbound,
            session: Session::new(self.registry.clone(), guard),
            shutdown: WatchStream::new(self.shutdown.clone()),
            done: false,
        })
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
    fn call(&mut self, req: tonic::Request<()>) -> Result<tonic::Request<()>, Status> {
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
