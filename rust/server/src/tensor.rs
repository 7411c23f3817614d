//! Tensors <-> values: specs, checked decoding of actions and settings, encoding of outputs.
//!
//! Every size a client declares is checked (by checked multiplication) against the spec and
//! the payload before anything is allocated from it.

use std::collections::HashMap;

use crate::error::{Failure, Reply};
use crate::gen::dm_env_rpc::v1::tensor::{self, Payload};
use crate::gen::dm_env_rpc::v1::tensor_spec::{self, Value};
use crate::gen::dm_env_rpc::v1::{DataType, Tensor, TensorSpec};

/// The dtypes this server sends.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DType {
    Float,
    Double,
    Bool,
    Int64,
    Uint32,
    String,
}

impl DType {
    fn proto(self) -> DataType {
        match self {
            DType::Float => DataType::Float,
            DType::Double => DataType::Double,
            DType::Bool => DataType::Bool,
            DType::Int64 => DataType::Int64,
            DType::Uint32 => DataType::Uint32,
            DType::String => DataType::String,
        }
    }
    /// Bytes per element on the wire (about: repeated fields are packed).
    pub fn size(self) -> usize {
        match self {
            DType::Double | DType::Int64 => 8,
            DType::Bool => 1,
            _ => 4,
        }
    }
}

/// The dtype of a payload, where it is one this server sends.
pub fn payload_dtype(p: &Option<Payload>) -> Option<DType> {
    match p {
        Some(Payload::Floats(_)) => Some(DType::Float),
        Some(Payload::Doubles(_)) => Some(DType::Double),
        Some(Payload::Bools(_)) => Some(DType::Bool),
        Some(Payload::Int64s(_)) => Some(DType::Int64),
        Some(Payload::Uint32s(_)) => Some(DType::Uint32),
        Some(Payload::Strings(_)) => Some(DType::String),
        _ => None,
    }
}

/// One named tensor of fixed shape, with optional scalar bounds.
#[derive(Clone, Debug, PartialEq)]
pub struct Spec {
    pub name: String,
    pub dtype: DType,
    pub shape: Vec<usize>,
    /// Scalar [min, max] of every element (sent in the dtype's payload).
    pub bounds: Option<(f64, f64)>,
}

impl Spec {
    pub fn new(name: impl Into<String>, dtype: DType, shape: &[usize]) -> Self {
        Spec { name: name.into(), dtype, shape: shape.to_vec(), bounds: None }
    }
    pub fn bounded(mut self, lo: f64, hi: f64) -> Self {
        self.bounds = Some((lo, hi));
        self
    }
    /// Number of elements.
    pub fn count(&self) -> usize {
        self.shape.iter().product()
    }

    /// The TensorSpec; bounds as 1-element arrays of the dtype (what `tensor_spec_utils.bounds` expects).
    pub fn to_proto(&self) -> TensorSpec {
        let value = |x: f64| {
            let payload = match self.dtype {
                DType::Float => tensor_spec::value::Payload::Floats(tensor::FloatArray { array: vec![x as f32] }),
                DType::Double => tensor_spec::value::Payload::Doubles(tensor::DoubleArray { array: vec![x] }),
                DType::Int64 => tensor_spec::value::Payload::Int64s(tensor::Int64Array { array: vec![x as i64] }),
                DType::Uint32 => tensor_spec::value::Payload::Uint32s(tensor::Uint32Array { array: vec![x as u32] }),
                DType::Bool | DType::String => return None,
            };
            Some(Value { payload: Some(payload) })
        };
        TensorSpec {
            name: self.name.clone(),
            shape: self.shape.iter().map(|&d| d as i32).collect(),
            dtype: self.dtype.proto() as i32,
            min: self.bounds.and_then(|(lo, _)| value(lo)),
            max: self.bounds.and_then(|(_, hi)| value(hi)),
        }
    }
}

/// The name of a payload's dtype, for messages.
pub fn payload_name(p: &Option<Payload>) -> &'static str {
    match p {
        None => "no payload",
        Some(Payload::Floats(_)) => "FLOAT",
        Some(Payload::Doubles(_)) => "DOUBLE",
        Some(Payload::Int8s(_)) => "INT8",
        Some(Payload::Int32s(_)) => "INT32",
        Some(Payload::Int64s(_)) => "INT64",
        Some(Payload::Uint8s(_)) => "UINT8",
        Some(Payload::Uint32s(_)) => "UINT32",
        Some(Payload::Uint64s(_)) => "UINT64",
        Some(Payload::Bools(_)) => "BOOL",
        Some(Payload::Strings(_)) => "STRING",
        Some(Payload::Protos(_)) => "PROTO",
    }
}

fn shape_text(shape: &[i32]) -> String {
    format!("{shape:?}")
}

/// Resolves a tensor's declared shape against `want` and its payload of `n` elements:
/// at most one -1 (inferred from `n`), dims equal to `want`'s, and `n` either the product
/// (computed by checked multiplication) or 1 (a broadcast). An empty shape is a scalar, which
/// broadcasts too. Returns whether the payload is a broadcast.
fn check_shape(name: &str, declared: &[i32], n: usize, want: &[usize]) -> Reply<bool> {
    let count: usize = want.iter().product();
    if declared.is_empty() {
        return match n {
            1 => Ok(count != 1),
            _ => Err(Failure::invalid(format!(
                "{name}: a tensor without a shape is a scalar, but it has {n} elements (expected shape {want:?})"
            ))),
        };
    }
    if declared.len() != want.len() {
        return Err(Failure::invalid(format!(
            "{name}: expected shape {want:?}, got {} ({} dimensions instead of {})",
            shape_text(declared),
            declared.len(),
            want.len()
        )));
    }
    let negatives = declared.iter().filter(|&&d| d < 0).count();
    if negatives > 1 {
        return Err(Failure::invalid(format!(
            "{name}: shape {} has {negatives} variable (-1) dimensions, at most 1 is allowed",
            shape_text(declared)
        )));
    }
    if let Some(d) = declared.iter().find(|&&d| d < -1) {
        return Err(Failure::invalid(format!("{name}: shape {}: dimension {d} is negative", shape_text(declared))));
    }
    // Product of the fixed dimensions, never overflowing whatever the client declares.
    let mut known: usize = 1;
    for &d in declared.iter().filter(|&&d| d >= 0) {
        known = known
            .checked_mul(d as usize)
            .ok_or_else(|| Failure::invalid(format!("{name}: shape {} has too many elements", shape_text(declared))))?;
    }
    let mut resolved = Vec::with_capacity(declared.len());
    for (&d, &w) in declared.iter().zip(want) {
        let d = if d == -1 {
            if known == 0 || !n.is_multiple_of(known) {
                return Err(Failure::invalid(format!(
                    "{name}: shape {} does not divide the {n} elements of the payload",
                    shape_text(declared)
                )));
            }
            n / known
        } else {
            d as usize
        };
        resolved.push(d);
        if d != w {
            break;
        }
    }
    if resolved != want {
        return Err(Failure::invalid(format!("{name}: expected shape {want:?}, got {}", shape_text(declared))));
    }
    if n == count {
        Ok(false)
    } else if n == 1 {
        Ok(true)
    } else {
        Err(Failure::invalid(format!(
            "{name}: shape {want:?} needs {count} elements (or 1 to broadcast), the payload has {n}"
        )))
    }
}

/// The float32 values of a FLOAT tensor of `spec`'s shape, broadcast to the full count.
/// Values are not checked here (the world names agents in its messages).
pub fn decode_floats<'a>(t: &'a Tensor, spec: &Spec, scratch: &'a mut Vec<f32>) -> Reply<&'a [f32]> {
    let Some(Payload::Floats(a)) = &t.payload else {
        return Err(Failure::invalid(format!(
            "{}: expected a FLOAT (float32) tensor, got {}",
            spec.name,
            payload_name(&t.payload)
        )));
    };
    let broadcast = check_shape(&spec.name, &t.shape, a.array.len(), &spec.shape)?;
    if broadcast {
        scratch.clear();
        scratch.resize(spec.count(), a.array[0]);
        Ok(scratch)
    } else {
        Ok(&a.array)
    }
}

/// One boolean per element of `shape` (a `mask`).
pub fn decode_bools(name: &str, t: &Tensor, shape: &[usize]) -> Reply<Vec<bool>> {
    let Some(Payload::Bools(a)) = &t.payload else {
        return Err(Failure::invalid(format!("{name}: expected a BOOL tensor, got {}", payload_name(&t.payload))));
    };
    let broadcast = check_shape(name, &t.shape, a.array.len(), shape)?;
    Ok(if broadcast { vec![a.array[0]; shape.iter().product()] } else { a.array.clone() })
}

/// Non-negative integers of any integer dtype (a `seed`, `num_envs`).
pub fn decode_u64s(name: &str, t: &Tensor) -> Reply<Vec<u64>> {
    fn conv<T: Copy + TryInto<u64> + std::fmt::Display>(name: &str, xs: &[T]) -> Reply<Vec<u64>> {
        xs.iter()
            .map(|&x| x.try_into().map_err(|_| Failure::invalid(format!("{name}: must be >= 0, got {x}"))))
            .collect()
    }
    let out = match &t.payload {
        Some(Payload::Int32s(a)) => conv(name, &a.array)?,
        Some(Payload::Int64s(a)) => conv(name, &a.array)?,
        Some(Payload::Uint32s(a)) => conv(name, &a.array)?,
        Some(Payload::Uint64s(a)) => a.array.clone(),
        Some(Payload::Uint8s(a)) => a.array.iter().map(|&b| u64::from(b)).collect(),
        Some(Payload::Int8s(a)) => conv(name, &a.array.iter().map(|&b| b as i8).collect::<Vec<_>>())?,
        p => return Err(Failure::invalid(format!("{name}: expected an integer tensor, got {}", payload_name(p)))),
    };
    check_declared(name, t, out.len())?;
    Ok(out)
}

/// A declared shape must hold exactly the payload's elements (settings take no broadcasts).
fn check_declared(name: &str, t: &Tensor, n: usize) -> Reply<()> {
    let mut count: usize = 1;
    for &d in &t.shape {
        if d < 0 {
            return Err(Failure::invalid(format!("{name}: shape {:?} has a negative dimension", t.shape)));
        }
        count = count
            .checked_mul(d as usize)
            .ok_or_else(|| Failure::invalid(format!("{name}: shape {:?} has too many elements", t.shape)))?;
    }
    if count != n {
        return Err(Failure::invalid(format!(
            "{name}: shape {:?} needs {count} elements, the payload has {n}",
            t.shape
        )));
    }
    Ok(())
}

/// A single value (a tensor with shape [] and one element).
pub fn scalar_u64(name: &str, t: &Tensor) -> Reply<u64> {
    let v = decode_u64s(name, t)?;
    if !t.shape.is_empty() || v.len() != 1 {
        return Err(Failure::invalid(format!("{name}: expected a scalar, got shape {:?}", t.shape)));
    }
    Ok(v[0])
}

/// A setting as JSON: a scalar for shape [], a list for a 1-D tensor. Any integer or float
/// dtype is accepted (Python clients pack ints as INT64 and floats as DOUBLE); the core's serde
/// types then say what is right for each option.
pub fn setting_json(name: &str, t: &Tensor) -> Reply<serde_json::Value> {
    use serde_json::Value as J;
    let num = |x: f64| serde_json::Number::from_f64(x).map(J::Number);
    let items: Option<Vec<J>> = match &t.payload {
        Some(Payload::Floats(a)) => a.array.iter().map(|&x| num(x as f64)).collect(),
        Some(Payload::Doubles(a)) => a.array.iter().map(|&x| num(x)).collect(),
        Some(Payload::Int8s(a)) => Some(a.array.iter().map(|&x| J::from(x as i8)).collect()),
        Some(Payload::Uint8s(a)) => Some(a.array.iter().map(|&x| J::from(x)).collect()),
        Some(Payload::Int32s(a)) => Some(a.array.iter().map(|&x| J::from(x)).collect()),
        Some(Payload::Int64s(a)) => Some(a.array.iter().map(|&x| J::from(x)).collect()),
        Some(Payload::Uint32s(a)) => Some(a.array.iter().map(|&x| J::from(x)).collect()),
        Some(Payload::Uint64s(a)) => Some(a.array.iter().map(|&x| J::from(x)).collect()),
        Some(Payload::Bools(a)) => Some(a.array.iter().map(|&x| J::from(x)).collect()),
        Some(Payload::Strings(a)) => Some(a.array.iter().map(|x| J::from(x.as_str())).collect()),
        p => return Err(Failure::invalid(format!("{name}: a setting cannot be {}", payload_name(p)))),
    };
    let items = items.ok_or_else(|| Failure::invalid(format!("{name}: must be finite")))?;
    check_declared(name, t, items.len())?;
    match t.shape.len() {
        0 => Ok(items.into_iter().next().unwrap_or(J::Null)),
        1 => Ok(J::Array(items)),
        _ => Err(Failure::invalid(format!("{name}: a setting is a scalar or a list, got shape {:?}", t.shape))),
    }
}

/// Settings of a request, by name, as JSON values.
pub fn settings_json(settings: &HashMap<String, Tensor>) -> Reply<Vec<(String, serde_json::Value)>> {
    let mut out = Vec::with_capacity(settings.len());
    for (k, t) in settings {
        out.push((k.clone(), setting_json(k, t)?));
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(out)
}

fn shape_i32(shape: &[usize]) -> Vec<i32> {
    shape.iter().map(|&d| d as i32).collect()
}

pub fn floats(shape: &[usize], v: Vec<f32>) -> Tensor {
    Tensor { shape: shape_i32(shape), payload: Some(Payload::Floats(tensor::FloatArray { array: v })) }
}
pub fn doubles(shape: &[usize], v: Vec<f64>) -> Tensor {
    Tensor { shape: shape_i32(shape), payload: Some(Payload::Doubles(tensor::DoubleArray { array: v })) }
}
pub fn bools(shape: &[usize], v: Vec<bool>) -> Tensor {
    Tensor { shape: shape_i32(shape), payload: Some(Payload::Bools(tensor::BoolArray { array: v })) }
}
pub fn int64s(shape: &[usize], v: Vec<i64>) -> Tensor {
    Tensor { shape: shape_i32(shape), payload: Some(Payload::Int64s(tensor::Int64Array { array: v })) }
}
pub fn uint32s(shape: &[usize], v: Vec<u32>) -> Tensor {
    Tensor { shape: shape_i32(shape), payload: Some(Payload::Uint32s(tensor::Uint32Array { array: v })) }
}
pub fn strings(shape: &[usize], v: Vec<String>) -> Tensor {
    Tensor { shape: shape_i32(shape), payload: Some(Payload::Strings(tensor::StringArray { array: v })) }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ft(shape: &[i32], v: Vec<f32>) -> Tensor {
        Tensor { shape: shape.to_vec(), payload: Some(Payload::Floats(tensor::FloatArray { array: v })) }
    }

    #[test]
    fn shapes_with_one_variable_dimension_and_broadcasts_resolve() {
        let spec = Spec::new("action", DType::Float, &[3, 2]);
        let mut s = vec![];
        assert_eq!(decode_floats(&ft(&[3, 2], vec![0.5; 6]), &spec, &mut s).unwrap().len(), 6);
        assert_eq!(decode_floats(&ft(&[-1, 2], vec![0.5; 6]), &spec, &mut s).unwrap().len(), 6);
        assert_eq!(decode_floats(&ft(&[3, 2], vec![0.25]), &spec, &mut s).unwrap(), &[0.25; 6]);
        assert_eq!(decode_floats(&ft(&[], vec![0.25]), &spec, &mut s).unwrap(), &[0.25; 6]);
    }

    #[test]
    fn bad_shapes_are_rejected_with_the_field_named() {
        let spec = Spec::new("action", DType::Float, &[3, 2]);
        let mut s = vec![];
        for (shape, n) in [(vec![3, 2, 1], 6), (vec![-1, -1], 6), (vec![3, 3], 9), (vec![3, 2], 5), (vec![-1, 4], 6)] {
            let e = decode_floats(&ft(&shape, vec![0.0; n]), &spec, &mut s).unwrap_err();
            assert_eq!(e.code, tonic::Code::InvalidArgument, "{shape:?}");
            assert!(e.message.starts_with("action: "), "{}", e.message);
        }
    }

    #[test]
    fn absurd_declared_shapes_fail_by_checked_multiplication() {
        let spec = Spec::new("action", DType::Float, &[3, 2]);
        let mut s = vec![];
        let e = decode_floats(&ft(&[i32::MAX, i32::MAX], vec![0.0]), &spec, &mut s).unwrap_err();
        assert!(e.message.contains("expected shape [3, 2]"), "{}", e.message);
        let t = Tensor {
            shape: vec![i32::MAX, i32::MAX, i32::MAX, i32::MAX],
            payload: Some(Payload::Int64s(tensor::Int64Array { array: vec![1] })),
        };
        let e = decode_u64s("seed", &t).unwrap_err();
        assert!(e.message.contains("too many elements"), "{}", e.message);
    }

    #[test]
    fn wrong_dtypes_are_rejected() {
        let spec = Spec::new("action", DType::Float, &[3, 2]);
        let t =
            Tensor { shape: vec![3, 2], payload: Some(Payload::Doubles(tensor::DoubleArray { array: vec![0.0; 6] })) };
        let e = decode_floats(&t, &spec, &mut vec![]).unwrap_err();
        assert_eq!(e.message, "action: expected a FLOAT (float32) tensor, got DOUBLE");
    }

    #[test]
    fn step_requests_are_written_and_read_as_prost_does() {
        use crate::gen::dm_env_rpc::v1::environment_request::Payload as Req;
        use crate::gen::dm_env_rpc::v1::{EnvironmentRequest, StepRequest};
        use prost::Message;
        let floats: Vec<f32> = (0..12).map(|i| i as f32 * 0.5 - 3.0).collect();
        let cases = [
            (vec![2, 3, 2], Some(&floats[..]), vec![1, 2, 300]),
            (vec![], None, vec![4]),
            (vec![6, 2], Some(&floats[..]), vec![]),
        ];
        for (shape, action, requested) in cases {
            let want = EnvironmentRequest {
                payload: Some(Req::Step(StepRequest {
                    actions: action.map(|a| (1, floats_of(&shape, a))).into_iter().collect(),
                    requested_observations: requested.clone(),
                })),
            };
            let frame = wire::step_request(&shape, action, &requested);
            assert_eq!(frame[5..], want.encode_to_vec()[..], "{shape:?}");
            assert_eq!(frame[..5], [&[0u8][..], &(frame.len() as u32 - 5).to_be_bytes()].concat()[..]);
            let Some(Req::Step(step)) = want.payload.clone() else { unreachable!() };
            assert_eq!(wire::decode_step_request(&frame[5..]), Some(step.clone()));
            // Every prefix: read alike, or left to prost (never a different message).
            for cut in 0..frame.len() - 5 {
                let part = &frame[5..5 + cut];
                if let Some(fast) = wire::decode_step_request(part) {
                    let slow = EnvironmentRequest::decode(part).expect("prost reads what the fast path read");
                    assert_eq!(slow.payload, Some(Req::Step(fast)), "cut at {cut}");
                }
            }
        }
        // Another dtype, another request, an unknown field: prost's to decode.
        let doubles = EnvironmentRequest {
            payload: Some(Req::Step(StepRequest {
                actions: [(
                    1,
                    Tensor {
                        shape: vec![2],
                        payload: Some(Payload::Doubles(tensor::DoubleArray { array: vec![1.0, 2.0] })),
                    },
                )]
                .into(),
                requested_observations: vec![],
            })),
        };
        assert_eq!(wire::decode_step_request(&doubles.encode_to_vec()), None);
        let leave = EnvironmentRequest { payload: Some(Req::LeaveWorld(Default::default())) };
        assert_eq!(wire::decode_step_request(&leave.encode_to_vec()), None);
        let mut unknown = wire::step_request(&[1], Some(&[0.5]), &[1])[5..].to_vec();
        unknown.extend_from_slice(&[0x20, 1]); // field 4, varint, at the top
        assert_eq!(wire::decode_step_request(&unknown), None);
    }

    fn floats_of(shape: &[usize], v: &[f32]) -> Tensor {
        floats(shape, v.to_vec())
    }

    #[test]
    fn settings_become_json() {
        let t = Tensor { shape: vec![], payload: Some(Payload::Int64s(tensor::Int64Array { array: vec![7] })) };
        assert_eq!(setting_json("seed", &t).unwrap(), serde_json::json!(7));
        let t = Tensor { shape: vec![2], payload: Some(Payload::Int64s(tensor::Int64Array { array: vec![0, 2] })) };
        assert_eq!(setting_json("controlled", &t).unwrap(), serde_json::json!([0, 2]));
        let t = Tensor {
            shape: vec![],
            payload: Some(Payload::Strings(tensor::StringArray { array: vec!["cbf".into()] })),
        };
        assert_eq!(setting_json("shield", &t).unwrap(), serde_json::json!("cbf"));
    }
}

/// A step reply's observations written straight from the env's buffers into protobuf wire
/// bytes: one copy per value (a memcpy for floats and bools), where building `Tensor`s and
/// letting prost encode them copies twice and writes each value by itself.
pub mod wire {
    /// Appends `x` as a protobuf varint.
    pub fn varint(mut x: u64, out: &mut Vec<u8>) {
        while x >= 0x80 {
            out.push((x as u8) | 0x80);
            x >>= 7;
        }
        out.push(x as u8);
    }

    fn varint_len(x: u64) -> usize {
        (64 - (x | 1).leading_zeros() as usize).div_ceil(7)
    }

    /// Values that a `Tensor` payload holds packed.
    pub trait Packed: Sized {
        /// Field number of the payload in `Tensor` (floats 1, doubles 2, uint32s 7, bools 9).
        const FIELD: u64;
        fn packed_len(v: &[Self]) -> usize;
        fn write(v: &[Self], out: &mut Vec<u8>);
    }
    /// Fixed-width values: the wire is little-endian, so on a little-endian machine one memcpy.
    macro_rules! packed_fixed {
        ($t:ty, $field:expr) => {
            impl Packed for $t {
                const FIELD: u64 = $field;
                fn packed_len(v: &[$t]) -> usize {
                    std::mem::size_of::<$t>() * v.len()
                }
                fn write(v: &[$t], out: &mut Vec<u8>) {
                    if cfg!(target_endian = "little") {
                        out.extend_from_slice(bytemuck::cast_slice(v));
                    } else {
                        for x in v {
                            out.extend_from_slice(&x.to_le_bytes());
                        }
                    }
                }
            }
        };
    }
    packed_fixed!(f32, 1);
    packed_fixed!(f64, 2);
    impl Packed for u32 {
        const FIELD: u64 = 7;
        fn packed_len(v: &[u32]) -> usize {
            v.iter().map(|&x| varint_len(x.into())).sum()
        }
        fn write(v: &[u32], out: &mut Vec<u8>) {
            for &x in v {
                varint(x.into(), out);
            }
        }
    }
    impl Packed for bool {
        const FIELD: u64 = 9;
        fn packed_len(v: &[bool]) -> usize {
            v.len()
        }
        fn write(v: &[bool], out: &mut Vec<u8>) {
            // A packed bool is the varint 0 or 1: one byte each, a bool's own byte.
            out.extend_from_slice(bytemuck::cast_slice(v));
        }
    }

    /// Bytes of a map entry `uid` -> a tensor of `shape` holding `v` (as [`map_entry`] writes it,
    /// its key and length included).
    pub fn map_entry_len<T: Packed>(uid: u64, shape: &[usize], v: &[T]) -> usize {
        let (_, _, entry) = entry_lens(uid, shape, v);
        1 + varint_len(entry as u64) + entry
    }

    /// (packed data, tensor, entry) lengths.
    fn entry_lens<T: Packed>(uid: u64, shape: &[usize], v: &[T]) -> (usize, usize, usize) {
        let data = T::packed_len(v);
        // Array { repeated array = 1 [packed] }: omitted when empty, as prost does.
        let array = if v.is_empty() { 0 } else { 1 + varint_len(data as u64) + data };
        let dims: usize = shape.iter().map(|&d| varint_len(d as u64)).sum();
        let tensor = 1
            + varint_len(array as u64)
            + array
            + if shape.is_empty() { 0 } else { 1 + varint_len(dims as u64) + dims };
        (data, tensor, 1 + varint_len(uid) + 1 + varint_len(tensor as u64) + tensor)
    }

    /// Appends one entry of a `map<uint64, Tensor>` field whose key byte is `key` (0x12:
    /// `StepResponse.observations`; 0x0a: `StepRequest.actions`): `uid` -> a tensor of `shape`
    /// holding `v`. Field order and lengths as prost writes them.
    pub fn map_entry<T: Packed>(key: u8, uid: u64, shape: &[usize], v: &[T], out: &mut Vec<u8>) {
        let (data, tensor, entry) = entry_lens(uid, shape, v);
        let dims: usize = shape.iter().map(|&d| varint_len(d as u64)).sum();
        let array = if v.is_empty() { 0 } else { 1 + varint_len(data as u64) + data };
        out.reserve(entry + 1 + varint_len(entry as u64));
        out.push(key);
        varint(entry as u64, out);
        out.push(0x08); // key = 1, varint
        varint(uid, out);
        out.push(0x12); // value = 2, length-delimited
        varint(tensor as u64, out);
        varint((T::FIELD << 3) | 2, out);
        varint(array as u64, out);
        if !v.is_empty() {
            out.push(0x0a);
            varint(data as u64, out);
            T::write(v, out);
        }
        if !shape.is_empty() {
            out.push(0x7a); // shape = 15, packed int32
            varint(dims as u64, out);
            for &d in shape {
                varint(d as u64, out);
            }
        }
    }

    /// Appends one `observations` map entry (field 2 of `StepResponse`): `uid` -> a tensor of
    /// `shape` holding `v`.
    pub fn observation<T: Packed>(uid: u64, shape: &[usize], v: &[T], out: &mut Vec<u8>) {
        map_entry(0x12, uid, shape, v, out)
    }

    /// The gRPC frame of `EnvironmentRequest { step: StepRequest { actions: {1: FLOAT tensor of
    /// `shape` holding `action`}, requested_observations } }`, written in one pass (prost
    /// writes packed floats one by one).
    pub fn step_request(shape: &[usize], action: Option<&[f32]>, requested: &[u64]) -> Vec<u8> {
        let entry = action.map_or(0, |a| map_entry_len(1, shape, a));
        let ids: usize = requested.iter().map(|&u| varint_len(u)).sum();
        let obs = if requested.is_empty() { 0 } else { 1 + varint_len(ids as u64) + ids };
        let step = entry + obs;
        let message = 1 + varint_len(step as u64) + step;
        let mut out = Vec::with_capacity(5 + message);
        out.resize(5, 0);
        out.push(0x1a); // EnvironmentRequest.step = 3
        varint(step as u64, &mut out);
        if let Some(a) = action {
            map_entry(0x0a, 1, shape, a, &mut out);
        }
        if !requested.is_empty() {
            out.push(0x12); // requested_observations = 2, packed
            varint(ids as u64, &mut out);
            for &u in requested {
                varint(u, &mut out);
            }
        }
        grpc_frame(&mut out, 5);
        out
    }

    /// A protobuf wire reader over one message.
    pub struct Reader<'a> {
        pub buf: &'a [u8],
    }

    impl<'a> Reader<'a> {
        pub fn done(&self) -> bool {
            self.buf.is_empty()
        }
        pub fn varint(&mut self) -> Option<u64> {
            let mut x = 0u64;
            for i in 0..10 {
                let (&b, rest) = self.buf.split_first()?;
                self.buf = rest;
                x |= u64::from(b & 0x7f) << (7 * i);
                if b < 0x80 {
                    return Some(x);
                }
            }
            None
        }
        /// (field number, wire type).
        pub fn key(&mut self) -> Option<(u64, u8)> {
            let k = self.varint()?;
            Some((k >> 3, (k & 7) as u8))
        }
        pub fn bytes(&mut self) -> Option<&'a [u8]> {
            let n = usize::try_from(self.varint()?).ok()?;
            if n > self.buf.len() {
                return None;
            }
            let (a, b) = self.buf.split_at(n);
            self.buf = b;
            Some(a)
        }
    }

    /// A step request decoded by one copy per FLOAT action array, or None for anything this
    /// does not read exactly as prost would (any other request, dtype or field), which prost
    /// then decodes.
    pub fn decode_step_request(message: &[u8]) -> Option<crate::gen::dm_env_rpc::v1::StepRequest> {
        use crate::gen::dm_env_rpc::v1::tensor::{FloatArray, Payload};
        use crate::gen::dm_env_rpc::v1::{StepRequest, Tensor};
        let mut top = Reader { buf: message };
        let (3, 2) = top.key()? else { return None };
        let mut step = Reader { buf: top.bytes()? };
        if !top.done() {
            return None;
        }
        let mut out = StepRequest::default();
        while !step.done() {
            match step.key()? {
                (1, 2) => {
                    let mut entry = Reader { buf: step.bytes()? };
                    let (mut uid, mut tensor) = (0u64, Tensor::default());
                    while !entry.done() {
                        match entry.key()? {
                            (1, 0) => uid = entry.varint()?,
                            (2, 2) => tensor = decode_float_tensor(entry.bytes()?)?,
                            _ => return None,
                        }
                    }
                    out.actions.insert(uid, tensor);
                }
                (2, 2) => {
                    let mut ids = Reader { buf: step.bytes()? };
                    while !ids.done() {
                        out.requested_observations.push(ids.varint()?);
                    }
                }
                (2, 0) => out.requested_observations.push(step.varint()?),
                _ => return None,
            }
        }
        return Some(out);

        /// A tensor with a FLOAT payload (packed) and a packed shape.
        fn decode_float_tensor(bytes: &[u8]) -> Option<Tensor> {
            let mut t = Reader { buf: bytes };
            let mut out = Tensor::default();
            while !t.done() {
                match t.key()? {
                    (1, 2) if out.payload.is_none() => {
                        let mut a = Reader { buf: t.bytes()? };
                        let mut values: Vec<f32> = vec![];
                        while !a.done() {
                            let (1, 2) = a.key()? else { return None };
                            let raw = a.bytes()?;
                            if !raw.len().is_multiple_of(4) || !cfg!(target_endian = "little") {
                                return None;
                            }
                            let start = values.len();
                            values.resize(start + raw.len() / 4, 0.0);
                            bytemuck::cast_slice_mut::<f32, u8>(&mut values[start..]).copy_from_slice(raw);
                        }
                        out.payload = Some(Payload::Floats(FloatArray { array: values }));
                    }
                    (15, 2) => {
                        let mut dims = Reader { buf: t.bytes()? };
                        while !dims.done() {
                            out.shape.push(dims.varint()? as i32);
                        }
                    }
                    (15, 0) => out.shape.push(t.varint()? as i32),
                    _ => return None,
                }
            }
            Some(out)
        }
    }

    /// Room left at the front of a step reply's buffer for its header (at most 22 bytes) and
    /// the gRPC frame prefix (5).
    pub const HEADROOM: usize = 32;

    /// Turns `buf` (`HEADROOM` bytes, then observation entries written by [`observation`])
    /// into `EnvironmentResponse { step: StepResponse { state, observations } }`: the header
    /// goes in front of the entries, so they are written once and never moved; returns where
    /// the message starts in `buf`.
    pub fn finish_step_response(state: i32, buf: &mut [u8]) -> usize {
        let inner = buf.len() - HEADROOM + if state == 0 { 0 } else { 1 + varint_len(state as u64) };
        let mut head = Vec::with_capacity(HEADROOM);
        head.push(0x1a); // EnvironmentResponse.step = 3, length-delimited
        varint(inner as u64, &mut head);
        if state != 0 {
            head.push(0x08); // StepResponse.state = 1
            varint(state as u64, &mut head);
        }
        let start = HEADROOM - head.len();
        buf[start..HEADROOM].copy_from_slice(&head);
        start
    }

    /// Writes the gRPC frame prefix (uncompressed, the length big-endian) in front of the
    /// message `buf[start..]`, which needs 5 bytes free before it; returns where the frame starts.
    pub fn grpc_frame(buf: &mut [u8], start: usize) -> usize {
        let len = (buf.len() - start) as u32;
        let at = start - 5;
        buf[at] = 0;
        buf[at + 1..start].copy_from_slice(&len.to_be_bytes());
        at
    }

    /// `message` as a gRPC frame.
    pub fn framed(message: &impl prost::Message) -> Vec<u8> {
        let mut buf = Vec::with_capacity(5 + message.encoded_len());
        buf.resize(5, 0);
        message.encode_raw(&mut buf);
        grpc_frame(&mut buf, 5);
        buf
    }

    /// The bytes of `EnvironmentResponse { step: StepResponse { state, observations } }`, where
    /// `observations` are entries written by [`observation`].
    pub fn step_response(state: i32, observations: &[u8]) -> Vec<u8> {
        let mut buf = vec![0; HEADROOM];
        buf.extend_from_slice(observations);
        let start = finish_step_response(state, &mut buf);
        buf.split_off(start)
    }
}
