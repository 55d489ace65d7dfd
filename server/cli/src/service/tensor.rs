//! Typed tensors on the wire: raw little-endian bytes with a dtype and a shape, one buffer per
//! field for the whole batch. A pool's batch buffers go into a reply without a copy
//! (`shared_f32s`: the reply holds a share of the buffer until it is encoded); small fields are
//! packed once, straight from their values into the reply's bytes. Decoding checks the dtype
//! and the shape before it reads a byte.

use std::sync::Arc;

use bytes::Bytes;
use nalgebra::Isometry3;

use super::error::ServiceError;
use super::proto::{Dtype, Tensor};

/// A pose as a row-major 4 x 4 homogeneous matrix.
pub fn matrix(iso: &Isometry3<f64>) -> [f64; 16] {
    let m = iso.to_homogeneous();
    std::array::from_fn(|k| m[(k / 4, k % 4)])
}

// The wire format is little-endian and the buffers are cast, not converted.
#[cfg(target_endian = "big")]
compile_error!("hcg-server packs tensors by casting native buffers: little-endian hosts only");

fn tensor(dtype: Dtype, shape: &[usize], data: impl Into<Bytes>) -> Tensor {
    Tensor {
        dtype: dtype as i32,
        shape: shape.iter().map(|&d| d as u32).collect(),
        data: data.into(),
    }
}

/// A share of a pool's buffer, seen as its little-endian bytes.
struct Shared<T>(Arc<Vec<T>>);

impl<T: bytemuck::Pod> AsRef<[u8]> for Shared<T> {
    fn as_ref(&self) -> &[u8] {
        bytemuck::cast_slice(&self.0)
    }
}

/// A float32 tensor over a shared buffer, without copying it: the pool writes its next step
/// in place once the reply is encoded and dropped (into a copy if it is still held).
pub fn shared_f32s(values: &Arc<Vec<f32>>, shape: &[usize]) -> Tensor {
    tensor(
        Dtype::Float32,
        shape,
        Bytes::from_owner(Shared(values.clone())),
    )
}

/// A uint16 tensor over a shared buffer, without copying it (as `shared_f32s`).
pub fn shared_u16s(values: &Arc<Vec<u16>>, shape: &[usize]) -> Tensor {
    tensor(
        Dtype::Uint16,
        shape,
        Bytes::from_owner(Shared(values.clone())),
    )
}

/// Packs values straight into a tensor's bytes, one pass, no buffer in between.
fn packed<T: bytemuck::Pod>(
    dtype: Dtype,
    values: impl ExactSizeIterator<Item = T>,
    shape: &[usize],
) -> Tensor {
    let mut data = Vec::with_capacity(values.len() * size_of::<T>());
    for v in values {
        data.extend_from_slice(bytemuck::bytes_of(&v));
    }
    tensor(dtype, shape, data)
}

pub fn f32s(values: &[f32], shape: &[usize]) -> Tensor {
    tensor(
        Dtype::Float32,
        shape,
        Bytes::copy_from_slice(bytemuck::cast_slice(values)),
    )
}

pub fn f64s(values: &[f64], shape: &[usize]) -> Tensor {
    tensor(
        Dtype::Float64,
        shape,
        Bytes::copy_from_slice(bytemuck::cast_slice(values)),
    )
}

pub fn u32s(values: &[u32], shape: &[usize]) -> Tensor {
    tensor(
        Dtype::Uint32,
        shape,
        Bytes::copy_from_slice(bytemuck::cast_slice(values)),
    )
}

pub fn f32s_of(values: impl ExactSizeIterator<Item = f32>, shape: &[usize]) -> Tensor {
    packed(Dtype::Float32, values, shape)
}

/// Row-major 4 x 4 matrices (`matrix`) as one float64 tensor.
pub fn matrices_of(values: impl ExactSizeIterator<Item = [f64; 16]>, shape: &[usize]) -> Tensor {
    packed(Dtype::Float64, values, shape)
}

pub fn u32s_of(values: impl ExactSizeIterator<Item = u32>, shape: &[usize]) -> Tensor {
    packed(Dtype::Uint32, values, shape)
}

pub fn u64s_of(values: impl ExactSizeIterator<Item = u64>, shape: &[usize]) -> Tensor {
    packed(Dtype::Uint64, values, shape)
}

pub fn u8s(values: Vec<u8>, shape: &[usize]) -> Tensor {
    tensor(Dtype::Uint8, shape, values)
}

pub fn bools(values: impl Iterator<Item = bool>, shape: &[usize]) -> Tensor {
    tensor(
        Dtype::Bool,
        shape,
        values.map(u8::from).collect::<Vec<u8>>(),
    )
}

/// Checks `t` is a `dtype` tensor of exactly `shape`; `field` names it in the error.
fn check(
    t: &Tensor,
    field: &'static str,
    dtype: Dtype,
    shape: &[usize],
) -> Result<(), ServiceError> {
    let got_dtype = Dtype::try_from(t.dtype).unwrap_or(Dtype::Unspecified);
    if got_dtype != dtype {
        return Err(ServiceError::invalid(
            field,
            format!(
                "dtype must be {}, got {}",
                dtype.as_str_name(),
                got_dtype.as_str_name()
            ),
        ));
    }
    if t.shape.len() != shape.len() || t.shape.iter().zip(shape).any(|(&a, &b)| a as usize != b) {
        return Err(ServiceError::invalid(
            field,
            format!("shape must be {shape:?}, got {:?}", t.shape),
        ));
    }
    let elem = match dtype {
        Dtype::Float32 | Dtype::Int32 | Dtype::Uint32 => 4,
        Dtype::Float64 | Dtype::Uint64 => 8,
        _ => 1,
    };
    let want = shape.iter().product::<usize>() * elem;
    if t.data.len() != want {
        return Err(ServiceError::invalid(
            field,
            format!("shape {shape:?} needs {want} bytes, got {}", t.data.len()),
        ));
    }
    Ok(())
}

/// A (B, 6) float32 action tensor as one array per env.
pub fn decode_actions(t: Option<&Tensor>, num_envs: usize) -> Result<Vec<[f32; 6]>, ServiceError> {
    let t = t.ok_or_else(|| ServiceError::invalid("actions", "missing".into()))?;
    check(t, "actions", Dtype::Float32, &[num_envs, 6])?;
    Ok(t.data
        .chunks_exact(24)
        .map(|row| {
            std::array::from_fn(|i| f32::from_le_bytes(row[4 * i..4 * i + 4].try_into().unwrap()))
        })
        .collect())
}

/// An optional (B,) bool tensor; absent means all false.
pub fn decode_grasp(
    t: Option<&Tensor>,
    num_envs: usize,
) -> Result<Option<Vec<bool>>, ServiceError> {
    let Some(t) = t else { return Ok(None) };
    check(t, "grasp", Dtype::Bool, &[num_envs])?;
    t.data
        .iter()
        .enumerate()
        .map(|(i, &b)| match b {
            0 => Ok(false),
            1 => Ok(true),
            _ => Err(ServiceError::invalid(
                "grasp",
                format!("grasp[{i}] is {b}, not 0 or 1"),
            )),
        })
        .collect::<Result<Vec<_>, _>>()
        .map(Some)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn actions_round_trip_little_endian() {
        let values = [
            0.01f32, -0.02, 0.03, 0.1, -0.2, 0.3, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0,
        ];
        let t = f32s(&values, &[2, 6]);
        assert_eq!(&t.data[..4], &0.01f32.to_le_bytes());
        let actions = decode_actions(Some(&t), 2).unwrap();
        assert_eq!(actions[1], [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    }

    #[test]
    fn shared_and_packed_tensors_hold_the_same_bytes_as_copied_ones() {
        let values = Arc::new(vec![0.5f32, -1.25, 3.0, f32::MAX]);
        let shared = shared_f32s(&values, &[2, 2]);
        assert_eq!(shared, f32s(&values, &[2, 2]));
        // The reply's bytes are the buffer itself, not a copy of it.
        assert_eq!(shared.data.as_ptr(), values.as_ptr() as *const u8);
        assert_eq!(f32s_of(values.iter().copied(), &[2, 2]), shared);
        let wide = [1u64 << 40, 7];
        assert_eq!(
            u64s_of(wide.iter().copied(), &[2]).data[..8],
            (1u64 << 40).to_le_bytes()
        );
    }

    #[test]
    fn wrong_shape_dtype_or_length_names_the_field() {
        let t = f32s(&[0.0; 12], &[2, 6]);
        let e = decode_actions(Some(&t), 3).unwrap_err().to_string();
        assert!(e.contains("actions") && e.contains("[3, 6]"), "{e}");
        let mut short = t.clone();
        short.data.truncate(short.data.len() - 1);
        assert!(
            decode_actions(Some(&short), 2)
                .unwrap_err()
                .to_string()
                .contains("bytes")
        );
        let wrong = u32s(&[0; 12], &[2, 6]);
        assert!(
            decode_actions(Some(&wrong), 2)
                .unwrap_err()
                .to_string()
                .contains("DTYPE_FLOAT32")
        );
        let g = u8s(vec![0, 2], &[2]);
        assert!(decode_grasp(Some(&g), 2).is_err());
        let g = bools([true, false].into_iter(), &[2]);
        assert_eq!(decode_grasp(Some(&g), 2).unwrap(), Some(vec![true, false]));
    }
}
