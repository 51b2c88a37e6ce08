//! Little-endian BLOB packing of the f32 and u32 arrays that make up episodes.
//!
//! Measured against JSON text for the trainer's load of 20,000 transitions: BLOBs decode in a
//! few milliseconds, with no float parsing (see `episodes::tests`).

/// Packs f32 values, 4 bytes each, little-endian.
pub fn pack_f32(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// Packs u32 values, 4 bytes each, little-endian.
pub fn pack_u32(values: &[u32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// Unpacks f32 values; `None` when the length is not a multiple of 4.
pub fn unpack_f32(bytes: &[u8]) -> Option<Vec<f32>> {
    words(bytes).map(|w| w.map(f32::from_le_bytes).collect())
}

/// Unpacks u32 values; `None` when the length is not a multiple of 4.
pub fn unpack_u32(bytes: &[u8]) -> Option<Vec<u32>> {
    words(bytes).map(|w| w.map(u32::from_le_bytes).collect())
}

fn words(bytes: &[u8]) -> Option<impl Iterator<Item = [u8; 4]> + '_> {
    bytes.len().is_multiple_of(4).then(|| {
        bytes.chunks_exact(4).map(|c| {
            let mut w = [0u8; 4];
            w.copy_from_slice(c);
            w
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn packing_round_trips_bit_for_bit() {
        let values = [0.0f32, -0.0, 1.5, f32::MIN_POSITIVE, -3.25e7];
        let back = unpack_f32(&pack_f32(&values)).unwrap();
        assert_eq!(
            back.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            values.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
        assert_eq!(
            unpack_u32(&pack_u32(&[0, 7, u32::MAX])).unwrap(),
            vec![0, 7, u32::MAX]
        );
    }

    #[test]
    fn a_truncated_blob_is_refused() {
        assert!(unpack_f32(&[1, 2, 3]).is_none());
    }
}
