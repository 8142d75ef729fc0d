//! KITTI velodyne scans (`.bin`): a headerless run of little-endian float32 × 4 (x, y, z,
//! reflectance) per point; the reflectance is dropped, and the point count comes from the file
//! size, which must be a multiple of 16 bytes.

use super::parse::{Parsed, check_count, malformed};

pub(super) fn parse_kitti_bin(bytes: &[u8], limit: usize) -> Parsed {
    if !bytes.len().is_multiple_of(16) {
        return malformed(format!(
            "{} bytes is not a multiple of 16 (4 float32 per point: x, y, z, reflectance)",
            bytes.len()
        ));
    }
    check_count(bytes.len() / 16, limit)?;
    Ok(bytes
        .chunks_exact(16)
        .map(|c| {
            let f = |k: usize| f32::from_le_bytes([c[k], c[k + 1], c[k + 2], c[k + 3]]) as f64;
            [f(0), f(4), f(8)]
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use crate::io::read_point_cloud;
    use crate::io::tests::{assert_close, malformed_reason, sample_points, write};

    #[test]
    fn kitti_bin_round_trip_and_errors() {
        let pts = sample_points();
        let mut b = Vec::new();
        for p in &pts {
            for v in p {
                b.extend((*v as f32).to_le_bytes());
            }
            b.extend(0.3f32.to_le_bytes());
        }
        let dir = tempfile::tempdir().unwrap();
        let p = write(dir.path(), "000000.bin", &b);
        assert_close(&read_point_cloud(&p).unwrap(), &pts, 1e-6);
        let p = write(dir.path(), "bad.bin", &b[..b.len() - 3]);
        assert!(malformed_reason(read_point_cloud(&p)).contains("multiple of 16"));
        let p = write(dir.path(), "empty.bin", b"");
        assert_eq!(malformed_reason(read_point_cloud(&p)), "no points");
    }
}
