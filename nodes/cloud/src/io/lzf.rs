//! LZF decompression (liblzf's format, as PCL's `binary_compressed` PCD uses it) and a
//! store-only compressor-free encoder for tests.
//!
//! Written here because the `lzf` crate is deprecated. The stream is a sequence of
//! control bytes: `000LLLLL` starts a literal run of `L + 1` bytes; `LLLooooo oooooooo`
//! (with `LLL` = 7 meaning one more length byte follows before the offset byte) copies
//! `len + 2` bytes from `offset + 1` bytes back in the output (runs may overlap).

/// Why an LZF stream does not decode to the announced size.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LzfError {
    /// Offset in the compressed input.
    pub at: usize,
    pub what: &'static str,
}

/// The most output one input byte can produce: a 3-byte back reference copies up to
/// 264 bytes (88 per byte); a caller checks an announced size against this before
/// allocating it.
pub const MAX_RATIO: u64 = 88;

/// Decompress `input`, which must expand to exactly `out_len` bytes.
///
/// # Errors
/// [`LzfError`] at the input offset where the stream is truncated, references data
/// before the output start, overruns `out_len`, or ends short of it.
pub fn decompress(input: &[u8], out_len: usize) -> Result<Vec<u8>, LzfError> {
    let mut out: Vec<u8> = Vec::with_capacity(out_len);
    let mut i = 0;
    let byte = |at: usize| input.get(at).copied().ok_or(LzfError { at, what: "stream ends inside a back reference" });
    while i < input.len() {
        let ctrl = usize::from(input[i]);
        let at = i;
        i += 1;
        if ctrl < 32 {
            let n = ctrl + 1;
            let lit = input.get(i..i + n).ok_or(LzfError { at, what: "literal run past the end of the stream" })?;
            if out.len() + n > out_len {
                return Err(LzfError { at, what: "output longer than the announced size" });
            }
            out.extend_from_slice(lit);
            i += n;
        } else {
            let mut len = ctrl >> 5;
            if len == 7 {
                len += usize::from(byte(i)?);
                i += 1;
            }
            len += 2;
            let back = ((ctrl & 0x1f) << 8) + usize::from(byte(i)?) + 1;
            i += 1;
            if back > out.len() {
                return Err(LzfError { at, what: "back reference before the start of the output" });
            }
            if out.len() + len > out_len {
                return Err(LzfError { at, what: "output longer than the announced size" });
            }
            let start = out.len() - back;
            for k in 0..len {
                let b = out[start + k];
                out.push(b);
            }
        }
    }
    if out.len() != out_len {
        return Err(LzfError { at: input.len(), what: "stream ends before the announced size" });
    }
    Ok(out)
}

/// Encode `data` as LZF literal runs only (valid LZF, no compression): lets tests build
/// `binary_compressed` files without a compressor.
pub fn encode_literal(data: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(data.len() + data.len() / 32 + 1);
    for chunk in data.chunks(32) {
        out.push((chunk.len() - 1) as u8);
        out.extend_from_slice(chunk);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn literal_and_overlapping_back_references() {
        // "abc" literal, then copy 6 bytes from 3 back (overlapping): "abcabcabc".
        let stream = [2, b'a', b'b', b'c', (4 << 5), 2];
        assert_eq!(decompress(&stream, 9).unwrap(), b"abcabcabc");
        // Long form: len field 7 + extra byte 1 → 10 bytes, 1 back.
        let stream = [0, b'x', (7 << 5), 1, 0];
        assert_eq!(decompress(&stream, 11).unwrap(), vec![b'x'; 11]);
        let data: Vec<u8> = (0..100u8).collect();
        assert_eq!(decompress(&encode_literal(&data), 100).unwrap(), data);
    }

    #[test]
    fn bad_streams_are_errors() {
        assert!(decompress(&[5, 1, 2], 6).is_err());
        assert!(decompress(&[(1 << 5), 0], 3).is_err());
        assert!(decompress(&[0, 1], 2).is_err());
        assert!(decompress(&[1, 1, 2], 1).is_err());
        assert!(decompress(&[0, 1, (7 << 5)], 20).is_err());
    }
}
