//! The bag files' output: one sequential stream written with `O_DIRECT`.
//!
//! A recorder writes gigabytes once and rarely reads them back while it runs. Through the
//! page cache every byte is copied into a newly allocated cache page; on a host that takes
//! free guest memory back (virtio-balloon free page reporting, as on the test VM) each new
//! page then costs a fault on the host as well, and buffered writes of a fresh 1 GB ran at
//! 0.25–0.4 GB/s where the disk takes 1.4–1.9 GB/s directly (`BENCHMARKS.md`, bags). A
//! long recording also fills the page cache with pages nobody will read.
//!
//! So bytes are gathered in one aligned block and written with `O_DIRECT` from there,
//! block after block, at aligned offsets. A flush (and the end of the file) writes the
//! whole blocks directly and the partial last block through a second, ordinary handle,
//! so everything written so far is in the file; the partial block stays in memory and
//! is written again, directly, once it fills. Where the file system refuses `O_DIRECT`
//! (tmpfs, some network or FUSE file systems) the sink writes through the ordinary
//! handle alone.

use std::fs::{File, OpenOptions};
use std::io;
use std::os::unix::fs::{FileExt, OpenOptionsExt};
use std::path::Path;

/// Alignment of memory, offsets and lengths for direct writes (a page: enough for any
/// logical block size of the device).
const ALIGN: usize = 4096;
/// The block gathered before a write (1 MB requests already reach the disk's rate here).
const BLOCK: usize = 4 << 20;

pub(crate) struct Sink {
    /// The `O_DIRECT` handle, while direct writes work.
    direct: Option<File>,
    /// An ordinary handle to the same file: partial blocks, and everything once direct
    /// writes are off.
    plain: File,
    /// `BLOCK + ALIGN` bytes; the block is `buf[off..off + BLOCK]`, aligned to `ALIGN`.
    buf: Vec<u8>,
    off: usize,
    /// Bytes gathered in the block.
    len: usize,
    /// File offset of the block's first byte (a multiple of `ALIGN` while direct).
    at: u64,
    /// Bytes were written since the last flush (a second flush, e.g. the drop's after
    /// the writer's own, has nothing to do).
    dirty: bool,
}

impl Sink {
    /// Creates (truncates) `path`.
    pub(crate) fn create(path: &Path) -> io::Result<Self> {
        let plain = OpenOptions::new().write(true).create(true).truncate(true).open(path)?;
        let direct = OpenOptions::new().write(true).custom_flags(libc::O_DIRECT).open(path).ok();
        let buf = vec![0u8; BLOCK + ALIGN];
        let off = buf.as_ptr().align_offset(ALIGN).min(ALIGN);
        Ok(Self { direct, plain, buf, off, len: 0, at: 0, dirty: false })
    }

    /// Whether blocks still go out with `O_DIRECT`.
    #[cfg(test)]
    fn is_direct(&self) -> bool {
        self.direct.is_some()
    }

    pub(crate) fn write_all(&mut self, mut data: &[u8]) -> io::Result<()> {
        self.dirty |= !data.is_empty();
        while !data.is_empty() {
            let n = (BLOCK - self.len).min(data.len());
            let (off, len) = (self.off, self.len);
            self.buf[off + len..off + len + n].copy_from_slice(&data[..n]);
            self.len += n;
            data = &data[n..];
            if self.len == BLOCK {
                self.write_block(BLOCK)?;
            }
        }
        Ok(())
    }

    /// Writes the first `n` gathered bytes at the block's offset and moves the rest to
    /// the front. `n` is a multiple of `ALIGN` unless direct writes are off.
    fn write_block(&mut self, n: usize) -> io::Result<()> {
        let block = &self.buf[self.off..self.off + n];
        match &self.direct {
            Some(f) => {
                if let Err(e) = f.write_all_at(block, self.at) {
                    // A file system that opens O_DIRECT files but rejects the writes (or a
                    // short write that broke the alignment): the ordinary handle from here.
                    tracing::debug!("bag: direct write refused ({e}); writing through the page cache");
                    self.direct = None;
                    self.plain.write_all_at(block, self.at)?;
                }
            }
            None => self.plain.write_all_at(block, self.at)?,
        }
        self.at += n as u64;
        self.buf.copy_within(self.off + n..self.off + self.len, self.off);
        self.len -= n;
        Ok(())
    }

    /// Puts every byte written so far into the file. The whole blocks go out directly;
    /// the partial last one through the ordinary handle, and stays gathered.
    pub(crate) fn flush(&mut self) -> io::Result<()> {
        if !self.dirty {
            return Ok(());
        }
        if self.direct.is_none() {
            if self.len > 0 {
                self.write_block(self.len)?;
            }
        } else {
            let whole = self.len / ALIGN * ALIGN;
            if whole > 0 {
                self.write_block(whole)?;
            }
            if self.len > 0 {
                self.plain.write_all_at(&self.buf[self.off..self.off + self.len], self.at)?;
            }
        }
        self.dirty = false;
        Ok(())
    }
}

impl Drop for Sink {
    /// As `BufWriter` does: what was written reaches the file (errors are the caller's
    /// to see through [`Sink::flush`]).
    fn drop(&mut self) {
        let _ = self.flush();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp(name: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("tjy_direct_{}_{name}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir.join("f.bin")
    }

    /// Writes of every size, flushes between them: the file holds exactly the bytes,
    /// after each flush and at the end.
    #[test]
    fn the_file_holds_every_byte_after_each_flush() {
        let path = temp("bytes");
        let mut s = Sink::create(&path).unwrap();
        let mut want = Vec::new();
        let mut x = 1u32;
        for (i, n) in [1usize, 4095, 1, 5000, BLOCK, 3 * BLOCK + 17, 0, 12, ALIGN].into_iter().enumerate() {
            let data: Vec<u8> = (0..n)
                .map(|_| {
                    x ^= x << 13;
                    x ^= x >> 17;
                    x ^= x << 5;
                    x as u8
                })
                .collect();
            s.write_all(&data).unwrap();
            want.extend_from_slice(&data);
            if i % 2 == 0 {
                s.flush().unwrap();
                assert!(std::fs::read(&path).unwrap() == want, "after write {i}");
            }
        }
        s.flush().unwrap();
        eprintln!("direct writes: {}", s.is_direct());
        drop(s);
        assert!(std::fs::read(&path).unwrap() == want);
        std::fs::remove_dir_all(path.parent().unwrap()).unwrap();
    }

    /// Where the file system has no O_DIRECT (/dev/shm is tmpfs), the same bytes arrive.
    #[test]
    fn without_direct_io_the_bytes_are_the_same() {
        let path = std::path::Path::new("/dev/shm").join(format!("tjy_direct_{}.bin", std::process::id()));
        let mut s = Sink::create(&path).unwrap();
        let data: Vec<u8> = (0..BLOCK + 100).map(|i| (i % 251) as u8).collect();
        s.write_all(&data).unwrap();
        s.flush().unwrap();
        assert!(std::fs::read(&path).unwrap() == data, "direct: {}", s.is_direct());
        std::fs::remove_file(&path).unwrap();
    }
}
