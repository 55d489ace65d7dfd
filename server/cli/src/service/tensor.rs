//! Typed tensors on the wire: raw little-endian bytes with a dtype and a shape, one buffer per
//! field for the whole batch. Encoding copies each buffer once; decoding checks the dtype and
//! the shape before it reads a byte.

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

fn tensor(dtype: Dtype, shape: &[usize], data: Vec<u8>) -> Tensor {
    Tensor {
        dtype: dtype as i32,
        shape: shape.iter().map(|&d| d as u32).collect(),
        data,
    }
}

pub fn f32s(values: &[f32], shape: &[usize]) -> Tensor {
    tensor(Dtype::Float32, shape, bytemuck::cast_slice(values).to_vec())
}

pub fn f64s(values: &[f64], shape: &[usize]) -> Tensor {
    tensor(Dtype::Float64, shape, bytemuck::cast_slice(values).to_vec())
}

pub fn u32s(values: &[u32], shape: &[usize]) -> Tensor {
    tensor(Dtype::Uint32, shape, bytemuck::cast_slice(values).to_vec())
}

pub fn u64s(values: &[u64], shape: &[usize]) -> Tensor {
    tensor(Dtype::Uint64, shape, bytemuck::cast_slice(values).to_vec())
}

pub fn u8s(values: Vec<u8>, shape: &[usize]) -> Tensor {
    tensor(Dtype::Uint8, shape, values)
}

pub fn bools(values: impl Iterator<Item = bool>, shape: &[usize]) -> Tensor {
    tensor(Dtype::Bool, shape, values.map(u8::from).collect())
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
    fn wrong_shape_dtype_or_length_names_the_field() {
        let t = f32s(&[0.0; 12], &[2, 6]);
        let e = decode_actions(Some(&t), 3).unwrap_err().to_string();
        assert!(e.contains("actions") && e.contains("[3, 6]"), "{e}");
        let mut short = t.clone();
        short.data.pop();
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
