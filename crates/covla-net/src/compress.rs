//! Payload compression with a hard cap on the decompressed size (zstd-bomb protection).

use std::io::Read;

use crate::NetError;

/// How a payload travels.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Compression {
    /// As is.
    #[default]
    None,
    /// One zstd frame at the given level (1..=22; 3 is zstd's default).
    Zstd {
        /// zstd level.
        level: i32,
    },
}

impl Compression {
    pub(crate) fn wire(self) -> crate::proto::federation::Compression {
        match self {
            Self::None => crate::proto::federation::Compression::None,
            Self::Zstd { .. } => crate::proto::federation::Compression::Zstd,
        }
    }
}

/// Encodes `payload` as `compression` says.
pub fn compress(payload: &[u8], compression: Compression) -> Result<Vec<u8>, NetError> {
    match compression {
        Compression::None => Ok(payload.to_vec()),
        Compression::Zstd { level } => zstd::bulk::compress(payload, level)
            .map_err(|e| NetError::Protocol(format!("zstd compression failed: {e}"))),
    }
}

/// Decodes a wire payload, refusing output larger than `limit` bytes without producing it.
/// An uncompressed payload is returned as it came, without a copy.
pub fn decompress(
    data: Vec<u8>,
    wire: crate::proto::federation::Compression,
    limit: u64,
) -> Result<Vec<u8>, NetError> {
    match wire {
        crate::proto::federation::Compression::None => {
            let bytes = data.len() as u64;
            if bytes > limit {
                return Err(NetError::TooLarge { bytes, limit });
            }
            Ok(data)
        }
        crate::proto::federation::Compression::Zstd => {
            let decoder = zstd::stream::read::Decoder::with_buffer(&data[..])
                .map_err(|e| NetError::Decompress(e.to_string()))?;
            // Reading one byte past the limit tells "exactly at the limit" from "over it"
            // while never holding more than limit + 1 bytes, whatever the frame claims. The
            // size the first frame declares (capped there too) is only a reservation, so the
            // output is not regrown and copied on the way up; a frame that claims more than it
            // holds costs address space, not memory.
            let hint = zstd::zstd_safe::get_frame_content_size(&data).ok().flatten().unwrap_or(0);
            let hint = usize::try_from(hint.min(limit.saturating_add(1))).unwrap_or(0);
            let mut out = crate::buffer::payload_buffer(hint);
            decoder
                .take(limit.saturating_add(1))
                .read_to_end(&mut out)
                .map_err(|e| NetError::Decompress(e.to_string()))?;
            let bytes = out.len() as u64;
            if bytes > limit {
                return Err(NetError::TooLarge { bytes, limit });
            }
            Ok(out)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::proto::federation::Compression as Wire;

    #[test]
    fn zstd_round_trips() {
        let data: Vec<u8> = (0..100_000u32).map(|i| (i % 251) as u8).collect();
        let packed = compress(&data, Compression::Zstd { level: 3 }).unwrap();
        assert!(packed.len() < data.len() / 10);
        assert_eq!(decompress(packed, Wire::Zstd, 100_000).unwrap(), data);
    }

    #[test]
    fn bomb_is_refused_at_the_limit() {
        // 64 MiB of zeros compress to a few KiB; the limit must stop decoding early.
        let zeros = vec![0u8; 64 << 20];
        let bomb = compress(&zeros, Compression::Zstd { level: 3 }).unwrap();
        assert!(bomb.len() < 1 << 16);
        match decompress(bomb, Wire::Zstd, 1 << 20) {
            Err(NetError::TooLarge { bytes, limit }) => {
                assert_eq!(limit, 1 << 20);
                assert_eq!(bytes, (1 << 20) + 1);
            }
            other => panic!("expected TooLarge, got {other:?}"),
        }
    }

    #[test]
    fn output_is_reserved_at_the_declared_size_and_later_frames_still_decode() {
        let data: Vec<u8> = (0..50_000u32).map(|i| (i % 7) as u8).collect();
        let packed = compress(&data, Compression::Zstd { level: 1 }).unwrap();
        let out = decompress(packed.clone(), Wire::Zstd, 1 << 20).unwrap();
        assert_eq!(out, data);
        assert_eq!(out.capacity(), data.len(), "filled without regrowing");
        // The first frame's size is only a hint: a second frame grows the output past it.
        let mut two = packed.clone();
        two.extend_from_slice(&packed);
        let mut both = data.clone();
        both.extend_from_slice(&data);
        assert_eq!(decompress(two, Wire::Zstd, 1 << 20).unwrap(), both);
    }

    #[test]
    fn garbage_and_oversize_plain_are_refused() {
        assert!(matches!(
            decompress(b"definitely not zstd".to_vec(), Wire::Zstd, 1000),
            Err(NetError::Decompress(_))
        ));
        assert!(matches!(decompress(vec![0; 11], Wire::None, 10), Err(NetError::TooLarge { .. })));
    }
}
