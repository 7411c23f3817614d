//! The gRPC face: one bidirectional `Process` stream per connection.
//!
//! Each stream gets a [`Session`] that runs on tokio's blocking pool (a step blocks, and a
//! batch step blocks on rayon), fed by a small task that reads the request stream. Both
//! channels are bounded, so a client that pipelines or stops reading is held back by HTTP/2
//! flow control instead of growing the server's memory. Replies keep the requests' order.

use std::sync::Arc;

use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use crate::gen::dm_env_rpc::v1::environment_server::Environment;
use crate::gen::dm_env_rpc::v1::{EnvironmentRequest, EnvironmentResponse};
use crate::session::{Registry, Session};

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

#[tonic::async_trait]
impl Environment for EnvService {
    type ProcessStream = ReceiverStream<Result<EnvironmentResponse, Status>>;

    async fn process(
        &self,
        request: Request<Streaming<EnvironmentRequest>>,
    ) -> Result<Response<Self::ProcessStream>, Status> {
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
                        let reply = session.handle(r);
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
