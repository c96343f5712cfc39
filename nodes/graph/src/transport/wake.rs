//! Fast wake-ups for iceoryx2 subscribers: an `eventfd` per subscriber, attached to its
//! wait set beside the iceoryx2 listener, and handed to each publisher over a unix
//! datagram socket (`SCM_RIGHTS`).
//!
//! iceoryx2's event service wakes a listener by sending a datagram to the listener's
//! socket path: a path lookup and a socket buffer per wake-up, then a receive on the
//! other side. Writing 8 bytes to an eventfd wakes the same `epoll_wait` with neither.
//! A C probe on this VM (one process blocked in `epoll_wait`, another waking it every
//! 10 ms, 500 wake-ups, a 0 µs request held on `/dev/cpu_dma_latency`) measured p50
//! 15–25 µs through an eventfd against 27–66 µs through a unix datagram, in alternating
//! runs (`BENCHMARKS.md`).
//!
//! **How the fd travels.** A publisher binds an inbox, a datagram socket at
//! [`inbox_path`] named by its tjy publisher id, before it sends anything. A subscriber
//! learns a publisher's id from the header of the first sample it takes from it, and
//! sends the publisher its eventfd with its iceoryx2 listener id as the datagram's bytes.
//! The publisher collects offers after a send that still needed iceoryx2's wake-up, and
//! keeps only descriptors that are eventfds. It writes to eventfds instead of
//! calling `notify()` only when every listener of the topic's event service has given it
//! one; otherwise (a subscriber that has not taken a sample yet, another program's
//! listener) it notifies through iceoryx2, which reaches every listener. Either way each
//! subscriber gets a wake-up, and before it blocks a subscriber drains whichever source
//! woke it.
//!
//! Offers for listeners that are gone are dropped at the next collection, so a
//! subscriber that died is not woken for ever; the inbox of a publisher that died is
//! removed by the next context of its domain ([`remove_stale_inboxes`]).

use iceoryx2::prelude::{FileDescriptor, FileDescriptorBased, SynchronousMultiplexing};
use std::io;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd, RawFd};
use std::os::unix::ffi::OsStrExt;
use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};

/// The longest socket path `sockaddr_un` holds (with its terminating zero).
const SUN_PATH: usize = 108;

/// A subscriber's eventfd (non-blocking), owned.
#[derive(Debug)]
pub(super) struct WakeFd(FileDescriptor);

impl FileDescriptorBased for WakeFd {
    fn file_descriptor(&self) -> &FileDescriptor {
        &self.0
    }
}

impl SynchronousMultiplexing for WakeFd {}

impl WakeFd {
    pub(super) fn new() -> io::Result<Self> {
        // SAFETY: eventfd takes no pointers; the result is checked before use.
        let fd = unsafe { libc::eventfd(0, libc::EFD_NONBLOCK | libc::EFD_CLOEXEC) };
        if fd < 0 {
            return Err(io::Error::last_os_error());
        }
        // SAFETY: `fd` is a fresh descriptor that nothing else owns.
        Ok(Self(unsafe { FileDescriptor::new_unchecked(fd) }))
    }

    fn raw(&self) -> RawFd {
        // SAFETY: the descriptor stays owned by `self`; the number is only read.
        unsafe { self.0.native_handle() }
    }

    /// Resets the counter (a read of the pending wake-ups); nothing pending is not an error.
    pub(super) fn drain(&self) {
        let mut v = 0u64;
        // SAFETY: reads 8 bytes into a live u64.
        let _ = unsafe { libc::read(self.raw(), std::ptr::from_mut(&mut v).cast(), 8) };
    }

    /// Sends this eventfd, with `listener_id` as the bytes, to the inbox at `path`.
    ///
    /// # Errors
    /// The OS error of the send (no inbox there, its queue full, the path too long).
    pub(super) fn offer(&self, path: &Path, listener_id: u128) -> io::Result<()> {
        let addr = sockaddr(path)?;
        let sock = UnixDatagram::unbound()?;
        let mut bytes = listener_id.to_le_bytes();
        let mut iov = libc::iovec { iov_base: bytes.as_mut_ptr().cast(), iov_len: bytes.len() };
        // Room for one descriptor's control message, aligned as cmsghdr wants.
        let mut control = [0u64; 4];
        // SAFETY: CMSG_SPACE is a size computation.
        let space = unsafe { libc::CMSG_SPACE(std::mem::size_of::<RawFd>() as u32) } as usize;
        debug_assert!(space <= std::mem::size_of_val(&control));
        // SAFETY: zeroed msghdr is valid; every pointer set below outlives the sendmsg call.
        let mut msg: libc::msghdr = unsafe { std::mem::zeroed() };
        msg.msg_name = std::ptr::from_ref(&addr).cast_mut().cast();
        msg.msg_namelen = std::mem::size_of::<libc::sockaddr_un>() as u32;
        msg.msg_iov = &mut iov;
        msg.msg_iovlen = 1;
        msg.msg_control = control.as_mut_ptr().cast();
        msg.msg_controllen = space as _;
        // SAFETY: the control buffer holds `space` bytes, so its first header and data fit.
        unsafe {
            let c = libc::CMSG_FIRSTHDR(&msg);
            (*c).cmsg_level = libc::SOL_SOCKET;
            (*c).cmsg_type = libc::SCM_RIGHTS;
            (*c).cmsg_len = libc::CMSG_LEN(std::mem::size_of::<RawFd>() as u32) as _;
            std::ptr::write_unaligned(libc::CMSG_DATA(c).cast::<RawFd>(), self.raw());
        }
        // SAFETY: `msg` points at live buffers for the whole call.
        let n = unsafe { libc::sendmsg(sock.as_raw_fd(), &msg, libc::MSG_DONTWAIT | libc::MSG_NOSIGNAL) };
        if n < 0 {
            return Err(io::Error::last_os_error());
        }
        Ok(())
    }
}

/// Adds one wake-up to an eventfd a subscriber offered; false if the write failed.
pub(super) fn ring(fd: &OwnedFd) -> bool {
    let one = 1u64;
    // SAFETY: writes 8 bytes from a live u64 to a descriptor this process owns.
    let n = unsafe { libc::write(fd.as_raw_fd(), std::ptr::from_ref(&one).cast(), 8) };
    n == 8
}

fn sockaddr(path: &Path) -> io::Result<libc::sockaddr_un> {
    let bytes = path.as_os_str().as_bytes();
    if bytes.len() >= SUN_PATH {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!(
                "socket path {} is {} bytes, over the {} a unix socket takes",
                path.display(),
                bytes.len(),
                SUN_PATH - 1
            ),
        ));
    }
    // SAFETY: a zeroed sockaddr_un is valid (an empty path).
    let mut addr: libc::sockaddr_un = unsafe { std::mem::zeroed() };
    addr.sun_family = libc::AF_UNIX as libc::sa_family_t;
    for (d, s) in addr.sun_path.iter_mut().zip(bytes) {
        *d = *s as libc::c_char;
    }
    Ok(addr)
}

/// Where the publisher `publisher_id` of `domain` takes offers (beside iceoryx2's own
/// files, under the domain's prefix, so [`super::shm::remove_domain_files`] removes it).
pub(super) fn inbox_path(root: &Path, domain: &str, publisher_id: u64) -> PathBuf {
    root.join(format!("tjy_{domain}_wake_{publisher_id:016x}.sock"))
}

/// A publisher's inbox: a bound, non-blocking datagram socket, unlinked on drop.
#[derive(Debug)]
pub(super) struct Inbox {
    sock: UnixDatagram,
    path: PathBuf,
}

impl Inbox {
    /// # Errors
    /// The OS error of creating or binding the socket (a path that is too long included).
    pub(super) fn bind(path: PathBuf) -> io::Result<Self> {
        sockaddr(&path)?; // the length, named as `offer` names it
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir)?;
        }
        let _ = std::fs::remove_file(&path); // a leftover of a dead process with our id
        let sock = UnixDatagram::bind(&path)?;
        sock.set_nonblocking(true)?;
        Ok(Self { sock, path })
    }

    /// Takes every offer waiting: `(listener id, eventfd)`. Datagrams of another shape
    /// (no descriptor or several, another length, cut short) are dropped, their
    /// descriptors closed.
    pub(super) fn collect(&self, mut f: impl FnMut(u128, OwnedFd)) {
        loop {
            let mut bytes = [0u8; 16];
            let mut iov = libc::iovec { iov_base: bytes.as_mut_ptr().cast(), iov_len: bytes.len() };
            let mut control = [0u64; 8];
            // SAFETY: zeroed msghdr is valid; the buffers outlive the call.
            let mut msg: libc::msghdr = unsafe { std::mem::zeroed() };
            msg.msg_iov = &mut iov;
            msg.msg_iovlen = 1;
            msg.msg_control = control.as_mut_ptr().cast();
            msg.msg_controllen = std::mem::size_of_val(&control) as _;
            // SAFETY: `msg` points at live buffers; MSG_CMSG_CLOEXEC marks received fds.
            let n =
                unsafe { libc::recvmsg(self.sock.as_raw_fd(), &mut msg, libc::MSG_DONTWAIT | libc::MSG_CMSG_CLOEXEC) };
            if n < 0 {
                let e = io::Error::last_os_error();
                if e.kind() == io::ErrorKind::Interrupted {
                    continue;
                }
                return; // EAGAIN: nothing more waiting
            }
            let mut fds = Vec::new();
            // SAFETY: walks the control messages the kernel wrote into `control`.
            unsafe {
                let mut c = libc::CMSG_FIRSTHDR(&msg);
                while !c.is_null() {
                    if (*c).cmsg_level == libc::SOL_SOCKET && (*c).cmsg_type == libc::SCM_RIGHTS {
                        let data = libc::CMSG_DATA(c).cast::<RawFd>();
                        let count =
                            ((*c).cmsg_len as usize - libc::CMSG_LEN(0) as usize) / std::mem::size_of::<RawFd>();
                        for i in 0..count {
                            fds.push(OwnedFd::from_raw_fd(std::ptr::read_unaligned(data.add(i))));
                        }
                    }
                    c = libc::CMSG_NXTHDR(&msg, c);
                }
            }
            let cut = msg.msg_flags & (libc::MSG_CTRUNC | libc::MSG_TRUNC) != 0;
            // Only an eventfd is ever written to: a descriptor of anything else (a file,
            // a pipe) sent here by mistake is closed, not fed 8 bytes per message.
            if n as usize == bytes.len() && fds.len() == 1 && !cut && is_eventfd(&fds[0]) {
                f(u128::from_le_bytes(bytes), fds.pop().expect("one descriptor"));
            } else {
                tracing::debug!(bytes = n, fds = fds.len(), "dropped a malformed wake-up offer");
            }
        }
    }
}

/// Whether `fd` is an eventfd (its `/proc/self/fd` link names it); false where that
/// cannot be read.
fn is_eventfd(fd: &OwnedFd) -> bool {
    std::fs::read_link(format!("/proc/self/fd/{}", fd.as_raw_fd()))
        .is_ok_and(|l| l.as_os_str().as_bytes() == b"anon_inode:[eventfd]")
}

impl Drop for Inbox {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

/// Removes the inboxes of `domain` under `root` that no process holds any more (a send
/// to them is refused); returns how many.
pub(super) fn remove_stale_inboxes(root: &Path, domain: &str) -> usize {
    let prefix = format!("tjy_{domain}_wake_");
    let Ok(rd) = std::fs::read_dir(root) else {
        return 0;
    };
    let mut removed = 0;
    for e in rd.flatten() {
        let name = e.file_name();
        if !name.as_bytes().starts_with(prefix.as_bytes()) {
            continue;
        }
        let path = e.path();
        // A socket file nobody has bound any more refuses a connection.
        let refused = UnixDatagram::unbound()
            .and_then(|u| u.connect(&path))
            .is_err_and(|e| e.kind() == io::ErrorKind::ConnectionRefused);
        if refused && std::fs::remove_file(&path).is_ok() {
            removed += 1;
        }
    }
    removed
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_offered_eventfd_wakes_the_original() {
        let dir = std::env::temp_dir().join(format!("tjy_wake_test_{}", std::process::id()));
        let path = inbox_path(&dir, "t", 7);
        let inbox = Inbox::bind(path.clone()).unwrap();
        let wake = WakeFd::new().unwrap();
        wake.offer(&path, 0xfeed_beef_u128 << 64 | 42).unwrap();
        let mut got = Vec::new();
        inbox.collect(|id, fd| got.push((id, fd)));
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].0, 0xfeed_beef_u128 << 64 | 42);
        assert!(ring(&got[0].1));
        assert!(ring(&got[0].1));
        let mut v = 0u64;
        // SAFETY: reads 8 bytes into a live u64.
        let n = unsafe { libc::read(wake.raw(), std::ptr::from_mut(&mut v).cast(), 8) };
        assert_eq!((n, v), (8, 2), "the received descriptor is the subscriber's eventfd");
        wake.drain(); // nothing pending: no error, no block
                      // Nothing more waiting: collect returns at once.
        inbox.collect(|_, _| panic!("no second offer"));
        drop(inbox);
        assert!(!path.exists(), "the inbox is unlinked on drop");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn malformed_offers_are_dropped_and_a_good_one_after_them_taken() {
        let dir = std::env::temp_dir().join(format!("tjy_wake_bad_{}", std::process::id()));
        let path = inbox_path(&dir, "b", 3);
        let inbox = Inbox::bind(path.clone()).unwrap();
        let s = std::os::unix::net::UnixDatagram::unbound().unwrap();
        s.send_to(&[0u8; 16], &path).unwrap(); // the right length, no descriptor
        s.send_to(b"short", &path).unwrap();
        s.send_to(&[1u8; 40], &path).unwrap(); // too long: cut short on receipt
                                               // A descriptor that is not an eventfd (a file's), offered as one would be.
        let file = std::fs::File::create(dir.join("not_an_eventfd")).unwrap();
        // SAFETY: the number stays owned by `file`, which outlives the wrapper.
        let not_eventfd = WakeFd(unsafe { FileDescriptor::non_owning_new_unchecked(file.as_raw_fd()) });
        not_eventfd.offer(&path, 8).unwrap();
        let wake = WakeFd::new().unwrap();
        wake.offer(&path, 9).unwrap();
        let mut got = Vec::new();
        inbox.collect(|id, fd| got.push((id, fd)));
        assert_eq!(got.iter().map(|(id, _)| *id).collect::<Vec<_>>(), vec![9]);
        drop(inbox);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_dead_inbox_is_removed_and_a_live_one_kept() {
        let dir = std::env::temp_dir().join(format!("tjy_wake_stale_{}", std::process::id()));
        let live = Inbox::bind(inbox_path(&dir, "s", 1)).unwrap();
        let dead = std::mem::ManuallyDrop::new(Inbox::bind(inbox_path(&dir, "s", 2)).unwrap());
        let dead_path = dead.path.clone();
        // SAFETY: the socket is read out once and the inbox is never dropped: the socket
        // closes and its file stays, as a crashed process leaves it.
        drop(unsafe { std::ptr::read(&dead.sock) });
        assert!(dead_path.exists());
        assert_eq!(remove_stale_inboxes(&dir, "s"), 1);
        assert!(!dead_path.exists());
        assert!(live.path.exists());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn an_offer_to_no_inbox_or_a_long_path_is_a_named_error() {
        let wake = WakeFd::new().unwrap();
        let e = wake.offer(Path::new("/nonexistent/tjy_x_wake.sock"), 1).unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::NotFound);
        let long = PathBuf::from(format!("/tmp/{}", "a".repeat(200)));
        let e = wake.offer(&long, 1).unwrap_err();
        assert!(e.to_string().contains("over the 107"), "{e}");
    }
}
