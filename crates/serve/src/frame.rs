//! The frame message of the WebSocket: one binary message per frame, all
//! little-endian — a u32 particle count N, then N × 3 f32 positions (m), then
//! N f32 speeds (m/s).

use crate::ServeError;

/// Encodes positions and the speeds of `vel`.
pub fn encode(pos: &[[f32; 3]], vel: &[[f32; 3]]) -> Vec<u8> {
    let n = pos.len();
    let mut out = Vec::with_capacity(4 + 16 * n);
    out.extend_from_slice(&(n as u32).to_le_bytes());
    for p in pos {
        for c in p {
            out.extend_from_slice(&c.to_le_bytes());
        }
    }
    for v in vel {
        let s = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        out.extend_from_slice(&s.to_le_bytes());
    }
    out
}

/// A decoded frame message.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    /// Positions (m).
    pub pos: Vec<[f32; 3]>,
    /// Speeds (m/s).
    pub speed: Vec<f32>,
}

/// Decodes a frame message; its length must be exactly 4 + 16 N bytes.
pub fn decode(bytes: &[u8]) -> Result<Frame, ServeError> {
    let bad = |why: String| ServeError::Frame(why);
    let head: [u8; 4] = bytes
        .get(..4)
        .and_then(|h| h.try_into().ok())
        .ok_or_else(|| bad(format!("{} bytes, shorter than the count", bytes.len())))?;
    let n = u32::from_le_bytes(head) as usize;
    if bytes.len() != 4 + 16 * n {
        return Err(bad(format!(
            "{} bytes for {n} particles (expected {})",
            bytes.len(),
            4 + 16 * n
        )));
    }
    let f = |k: usize| f32::from_le_bytes(bytes[4 + 4 * k..8 + 4 * k].try_into().expect("4 bytes"));
    Ok(Frame {
        pos: (0..n)
            .map(|i| [f(3 * i), f(3 * i + 1), f(3 * i + 2)])
            .collect(),
        speed: (0..n).map(|i| f(3 * n + i)).collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_frame_round_trips_and_a_cut_one_is_refused() {
        let pos = vec![[1.0, -2.0, 3.5], [0.25, 0.0, -1e-3]];
        let vel = vec![[3.0, 4.0, 0.0], [0.0, 0.0, -2.0]];
        let bytes = encode(&pos, &vel);
        assert_eq!(bytes.len(), 4 + 32);
        assert_eq!(&bytes[..4], &[2, 0, 0, 0]);
        let f = decode(&bytes).unwrap();
        assert_eq!(f.pos, pos);
        assert_eq!(f.speed, vec![5.0, 2.0]);
        assert!(decode(&bytes[..35]).is_err());
        assert!(decode(&bytes[..3]).is_err());
    }
}
