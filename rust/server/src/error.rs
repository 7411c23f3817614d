//! A request's failure: a gRPC code and a message that names the field and the value, sent
//! in-band as the `google.rpc.Status` of an `EnvironmentResponse` (the stream stays open).

use formation_core::Kind;
use tonic::Code;

use crate::gen::google::rpc::Status;

/// Type of the detail that carries the core's error kind.
pub const KIND_TYPE_URL: &str = "type.googleapis.com/google.protobuf.StringValue";

/// Why a request failed.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Failure {
    pub code: Code,
    pub message: String,
    /// The core's error kind, sent as a detail ([`Kind::name`]) so that clients re-raise the
    /// in-process exception type.
    pub kind: Option<Kind>,
}

/// A request's result.
pub type Reply<T> = Result<T, Failure>;

impl Failure {
    pub fn new(code: Code, message: impl Into<String>) -> Self {
        Failure { code, message: message.into(), kind: None }
    }
    /// The core's error: its kind gives the code and the detail, its text the message (the
    /// same as in process).
    pub fn core(e: &formation_core::Error) -> Self {
        let kind = e.kind();
        let code = Code::from_i32(kind.grpc_code() as i32);
        Failure { code, message: e.to_string(), kind: Some(kind) }
    }
    /// A malformed request: a bad setting, tensor, action or observation id.
    pub fn invalid(message: impl Into<String>) -> Self {
        Failure::new(Code::InvalidArgument, message)
    }
    /// A request in the wrong state (not joined, already joined, world in use, world broken).
    pub fn precondition(message: impl Into<String>) -> Self {
        Failure::new(Code::FailedPrecondition, message)
    }
    /// An unknown world or property.
    pub fn not_found(message: impl Into<String>) -> Self {
        Failure::new(Code::NotFound, message)
    }
    /// Over a limit of the server (connections, worlds, env size, message size).
    pub fn exhausted(message: impl Into<String>) -> Self {
        Failure::new(Code::ResourceExhausted, message)
    }
    /// A failure inside the simulation (the world is then marked broken).
    pub fn internal(message: impl Into<String>) -> Self {
        Failure::new(Code::Internal, message)
    }
    /// A request this server does not serve (an unknown extension).
    pub fn unimplemented(message: impl Into<String>) -> Self {
        Failure::new(Code::Unimplemented, message)
    }

    /// The in-band status; the kind goes in a `google.protobuf.StringValue` detail.
    pub fn to_status(&self) -> Status {
        let details = self
            .kind
            .iter()
            .map(|k| {
                let k = k.name();
                // StringValue: field 1, length-delimited.
                let mut value = vec![0x0a];
                prost::encoding::encode_varint(k.len() as u64, &mut value);
                value.extend_from_slice(k.as_bytes());
                prost_types::Any { type_url: KIND_TYPE_URL.into(), value }
            })
            .collect();
        Status { code: self.code as i32, message: self.message.clone(), details }
    }

    /// The same failure as a stream-ending gRPC status.
    pub fn to_grpc(&self) -> tonic::Status {
        tonic::Status::new(self.code, self.message.clone())
    }
}

impl std::fmt::Display for Failure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:?}: {}", self.code, self.message)
    }
}

impl std::error::Error for Failure {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_core_error_keeps_its_kind_code_and_text() {
        let e = formation_core::Error::limit("num_envs", "too many");
        let f = Failure::core(&e);
        assert_eq!(
            (f.code, f.kind, f.message.as_str()),
            (Code::ResourceExhausted, Some(Kind::Limit), "num_envs: too many")
        );
        let s = f.to_status();
        assert_eq!(s.code, Code::ResourceExhausted as i32);
        assert_eq!(s.details.len(), 1);
        assert_eq!(s.details[0].type_url, KIND_TYPE_URL);
        assert_eq!(s.details[0].value, b"\x0a\x05Limit");
    }
}
