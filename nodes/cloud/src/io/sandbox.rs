//! A decode run in a forked child process, so that a decoder that crashes the process
//! (a stack overflow, an abort) costs an error instead of the caller's process.
//!
//! Why: laz 0.13's layered (LAZ 1.4) GPS-time decoder recurses once per "switch
//! sequence" symbol over a layer it has already copied into memory; a corrupt layer can
//! repeat that symbol until any stack ends (found by fuzzing; BENCHMARKS.md, "Fuzzing").
//! A stack overflow is a signal, not a panic: no `catch_unwind` sees it, and no read of
//! ours comes between the recursion's levels to refuse. So the decode runs in a child:
//! - `fork` from the calling thread, whose (large) stack the child inherits; the child
//!   runs only the decoder on its copy of the bytes, sends the cloud back over a pipe and
//!   leaves with `_exit` (no atexit handlers, no destructors of the parent's state). glibc's
//!   malloc is fork-safe; nothing else the decoder touches takes a lock.
//! - The child resets the crash signals to their default action, so a crash ends it
//!   quietly (no crash report from a handler the parent installed, e.g. libFuzzer's).
//! - The parent reads the cloud, then the exit status: exit 0 = decoded, 1 = the decoder
//!   returned an error (the caller repeats the decode in-process to get the typed error:
//!   the child has just shown that this input returns), a signal = crashed.
//!
//! Cost: one `fork` (page tables copied, pages shared copy-on-write) and one copy of the
//! decoded columns through the pipe, small beside LAZ decoding itself; while the cloud
//! crosses, it is in memory twice (the child's and the parent's copy).

use crate::cloud::{Cloud, Extra, Organised, Scalar};
use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Write};
use std::os::fd::FromRawFd;

/// How a child's decode ended.
pub(crate) enum Child {
    /// The child decoded the cloud.
    Decoded(Cloud),
    /// The decoder returned an error (not a crash).
    Failed,
    /// The child died of a signal: what it was.
    Crashed(String),
    /// No child could be made (pipe or fork failed): decode in-process instead.
    Unavailable,
}

/// Run `decode` in a forked child and bring its cloud back.
pub(crate) fn run(decode: impl FnOnce() -> Option<Cloud>) -> Child {
    let mut fds = [0; 2];
    // SAFETY: `fds` is a valid two-element array for pipe2 to fill.
    if unsafe { libc::pipe2(fds.as_mut_ptr(), libc::O_CLOEXEC) } != 0 {
        return Child::Unavailable;
    }
    let (rd, wr) = (fds[0], fds[1]);
    // SAFETY: fork has no memory-safety preconditions; the child below runs only the
    // decoder and leaves with _exit.
    let pid = unsafe { libc::fork() };
    if pid < 0 {
        // SAFETY: both descriptors were just opened here and are owned by nobody else.
        unsafe {
            libc::close(rd);
            libc::close(wr);
        }
        return Child::Unavailable;
    }
    if pid == 0 {
        // SAFETY (the whole child): `rd` is ours to close; signal() with SIG_DFL is
        // async-signal-safe; `wr` is owned by the File from here on; _exit never returns.
        unsafe {
            libc::close(rd);
            for sig in [libc::SIGSEGV, libc::SIGBUS, libc::SIGABRT, libc::SIGILL, libc::SIGFPE, libc::SIGTRAP] {
                libc::signal(sig, libc::SIG_DFL);
            }
            let code = match decode() {
                Some(cloud) => {
                    let mut w = BufWriter::with_capacity(1 << 20, File::from_raw_fd(wr));
                    if send(&mut w, &cloud).and_then(|()| w.flush()).is_ok() {
                        0
                    } else {
                        2
                    }
                }
                None => 1,
            };
            libc::_exit(code);
        }
    }
    // SAFETY: the parent's copy of the write end is not used here; `rd` is owned by the
    // File from here on.
    let received = unsafe {
        libc::close(wr);
        recv(&mut BufReader::with_capacity(1 << 20, File::from_raw_fd(rd)))
    };
    let mut status = 0;
    loop {
        // SAFETY: `pid` is our own child; `status` is a valid out-pointer.
        let r = unsafe { libc::waitpid(pid, &mut status, 0) };
        if r == pid {
            break;
        }
        if r < 0 && std::io::Error::last_os_error().kind() != std::io::ErrorKind::Interrupted {
            return Child::Unavailable;
        }
    }
    if libc::WIFSIGNALED(status) {
        return Child::Crashed(signal_name(libc::WTERMSIG(status)));
    }
    match (libc::WEXITSTATUS(status), received) {
        (0, Ok(cloud)) => Child::Decoded(cloud),
        (1, _) => Child::Failed,
        // The child decoded but could not hand the cloud over: decode in-process.
        _ => Child::Unavailable,
    }
}

fn signal_name(sig: i32) -> String {
    let name = match sig {
        libc::SIGSEGV => "SIGSEGV (a stack overflow or a memory fault)",
        libc::SIGBUS => "SIGBUS",
        libc::SIGABRT => "SIGABRT (an abort: out of memory, or a panic while panicking)",
        libc::SIGILL => "SIGILL",
        libc::SIGFPE => "SIGFPE",
        libc::SIGKILL => "SIGKILL (killed from outside, e.g. by the OOM killer)",
        _ => return format!("signal {sig}"),
    };
    name.to_string()
}

/// Values that cross the pipe as their native bytes (parent and child are one build on
/// one machine, so no byte order is chosen).
trait Wire: Copy {
    const SIZE: usize;
    fn put(self, out: &mut Vec<u8>);
    fn get(b: &[u8]) -> Self;
}

macro_rules! wire_num {
    ($($t:ty),*) => {$(
        impl Wire for $t {
            const SIZE: usize = std::mem::size_of::<$t>();
            fn put(self, out: &mut Vec<u8>) {
                out.extend_from_slice(&self.to_ne_bytes());
            }
            fn get(b: &[u8]) -> Self {
                <$t>::from_ne_bytes(b.try_into().unwrap_or_default())
            }
        }
    )*};
}
wire_num!(u8, u32, u64, f32, f64);

impl<T: Wire> Wire for [T; 3] {
    const SIZE: usize = 3 * T::SIZE;
    fn put(self, out: &mut Vec<u8>) {
        self.into_iter().for_each(|v| v.put(out));
    }
    fn get(b: &[u8]) -> Self {
        [T::get(&b[..T::SIZE]), T::get(&b[T::SIZE..2 * T::SIZE]), T::get(&b[2 * T::SIZE..])]
    }
}

/// Values per block written or read at a time.
const BLOCK: usize = 4096;

fn send_all<T: Wire>(w: &mut impl Write, values: &[T]) -> std::io::Result<()> {
    (values.len() as u64).put_to(w)?;
    let mut buf = Vec::with_capacity(BLOCK * T::SIZE);
    for block in values.chunks(BLOCK) {
        buf.clear();
        block.iter().for_each(|v| v.put(&mut buf));
        w.write_all(&buf)?;
    }
    Ok(())
}

fn recv_all<T: Wire>(r: &mut impl Read) -> std::io::Result<Vec<T>> {
    let n = usize::try_from(u64::get_from(r)?).map_err(std::io::Error::other)?;
    let mut out = Vec::with_capacity(n);
    let mut buf = vec![0u8; BLOCK * T::SIZE];
    while out.len() < n {
        let k = (n - out.len()).min(BLOCK);
        let bytes = &mut buf[..k * T::SIZE];
        r.read_exact(bytes)?;
        out.extend(bytes.chunks_exact(T::SIZE).map(T::get));
    }
    Ok(out)
}

trait Single: Wire {
    fn put_to(self, w: &mut impl Write) -> std::io::Result<()> {
        let mut b = Vec::with_capacity(Self::SIZE);
        self.put(&mut b);
        w.write_all(&b)
    }
    fn get_from(r: &mut impl Read) -> std::io::Result<Self> {
        let mut b = [0u8; 8];
        r.read_exact(&mut b[..Self::SIZE])?;
        Ok(Self::get(&b[..Self::SIZE]))
    }
}
impl Single for u8 {}
impl Single for u32 {}
impl Single for u64 {}

fn send_opt<T: Wire>(w: &mut impl Write, column: &Option<Vec<T>>) -> std::io::Result<()> {
    match column {
        Some(v) => {
            1u8.put_to(w)?;
            send_all(w, v)
        }
        None => 0u8.put_to(w),
    }
}

fn recv_opt<T: Wire>(r: &mut impl Read) -> std::io::Result<Option<Vec<T>>> {
    Ok(if u8::get_from(r)? == 1 { Some(recv_all(r)?) } else { None })
}

const SCALARS: [Scalar; 10] = [
    Scalar::I8,
    Scalar::U8,
    Scalar::I16,
    Scalar::U16,
    Scalar::I32,
    Scalar::U32,
    Scalar::I64,
    Scalar::U64,
    Scalar::F32,
    Scalar::F64,
];

fn send(w: &mut impl Write, cloud: &Cloud) -> std::io::Result<()> {
    // Destructured, so that a new field of `Cloud` fails to compile here until it is sent.
    let Cloud { xyz, intensity, rgb, label, normals, extra, organised } = cloud;
    send_all(w, xyz)?;
    send_opt(w, intensity)?;
    send_opt(w, rgb)?;
    send_opt(w, label)?;
    send_opt(w, normals)?;
    (extra.len() as u64).put_to(w)?;
    for e in extra {
        send_all(w, e.name.as_bytes())?;
        let tag = SCALARS.iter().position(|s| *s == e.datatype).unwrap_or_default();
        (tag as u8).put_to(w)?;
        send_all(w, &e.values)?;
    }
    match organised {
        Some(o) => {
            1u8.put_to(w)?;
            o.width.put_to(w)?;
            o.height.put_to(w)
        }
        None => 0u8.put_to(w),
    }
}

fn recv(r: &mut impl Read) -> std::io::Result<Cloud> {
    let xyz = recv_all(r)?;
    let intensity = recv_opt(r)?;
    let rgb = recv_opt(r)?;
    let label = recv_opt(r)?;
    let normals = recv_opt(r)?;
    let n_extra = u64::get_from(r)?;
    let mut extra = Vec::new();
    for _ in 0..n_extra {
        let name = String::from_utf8(recv_all(r)?).map_err(std::io::Error::other)?;
        let datatype = SCALARS.get(usize::from(u8::get_from(r)?)).copied().unwrap_or(Scalar::F64);
        extra.push(Extra { name, datatype, values: recv_all(r)? });
    }
    let organised = if u8::get_from(r)? == 1 {
        Some(Organised { width: u32::get_from(r)?, height: u32::get_from(r)? })
    } else {
        None
    };
    Ok(Cloud { xyz, intensity, rgb, label, normals, extra, organised })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Cloud {
        let n = 10_000;
        Cloud {
            xyz: (0..n).map(|i| [i as f64, -(i as f64) * 0.5, 1e6 + i as f64 * 1e-3]).collect(),
            intensity: Some((0..n).map(|i| i as f32 * 0.25).collect()),
            rgb: Some((0..n).map(|i| [i as u8, (i >> 8) as u8, 7]).collect()),
            label: None,
            normals: Some((0..n).map(|i| [0.0, (i as f32).sin(), f32::NAN]).collect()),
            extra: vec![
                Extra {
                    name: "gps_time".into(),
                    datatype: Scalar::F64,
                    values: (0..n).map(|i| i as f64 * 1e-5).collect(),
                },
                Extra { name: "é".into(), datatype: Scalar::I16, values: vec![-3.0; n] },
            ],
            organised: Some(Organised { width: 100, height: 100 }),
        }
    }

    fn same(a: &Cloud, b: &Cloud) -> bool {
        // NaN-aware: compare the bit patterns through Debug output of the columns.
        format!("{a:?}") == format!("{b:?}")
    }

    #[test]
    fn a_cloud_crosses_the_pipe_unchanged() {
        let cloud = sample();
        let mut bytes = Vec::new();
        send(&mut bytes, &cloud).expect("send");
        let back = recv(&mut bytes.as_slice()).expect("recv");
        assert!(same(&cloud, &back));
    }

    #[test]
    fn a_child_hands_its_cloud_back() {
        match run(|| Some(sample())) {
            Child::Decoded(c) => assert!(same(&c, &sample())),
            _ => panic!("the child's cloud did not come back"),
        }
    }

    #[test]
    fn a_failed_decode_and_a_crash_are_told_apart() {
        assert!(matches!(run(|| None), Child::Failed));
        // SIGSEGV by raising it: the crash a stack overflow is.
        // SAFETY: raise() with a valid signal number; it ends the child.
        match run(|| unsafe {
            libc::raise(libc::SIGSEGV);
            None
        }) {
            Child::Crashed(what) => assert!(what.contains("SIGSEGV"), "{what}"),
            _ => panic!("a crash was not reported"),
        }
    }
}
