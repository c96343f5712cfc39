//! CPU affinity: which CPUs a node (a process, or a thread of a composed graph) runs on.
//!
//! A message that wakes a blocked subscriber on another CPU has to wake that CPU first.
//! On bare metal that is an inter-processor interrupt and an idle-state exit; in a
//! virtual machine whose idle vCPUs halt (no cpuidle driver, or one whose polling is
//! switched off), it is the hypervisor scheduling the halted vCPU back, tens of
//! microseconds that no transport can save (`BENCHMARKS.md`, "iceoryx2 latency"). A
//! subscriber on the publisher's CPU is woken by a plain context switch instead. Pinning
//! latency-critical nodes is the usual practice on robots (`taskset`, cgroup cpusets,
//! `isolcpus`); launch files say it per node with `cpus`, and `tjy bench transport` with
//! `--cpus`.
//!
//! The price is the other side of the same trade: nodes pinned together share that CPU's
//! time, so a node that computes (a segmenter) should not share the CPU of a node that
//! must answer quickly.

use std::fmt;

/// A set of CPU numbers, as Linux numbers them (`0-3,6`, as `taskset -c` takes them).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct CpuSet(Vec<usize>);

/// A CPU list that cannot be used: malformed, empty, or naming CPUs this process may not
/// run on.
#[derive(Debug, Clone, thiserror::Error)]
pub enum CpuSetError {
    #[error("'{text}' is not a CPU list ({why}); write it as taskset -c does: 0,2-3")]
    Syntax { text: String, why: String },
    #[error("the CPU list is empty")]
    Empty,
    #[error("CPU {cpu} is not one this process may run on (allowed: {allowed})")]
    Unavailable { cpu: usize, allowed: CpuSet },
    #[error("cannot set the CPU affinity to {set}: {why}")]
    Set { set: CpuSet, why: String },
}

impl CpuSet {
    /// The CPUs of `list`, sorted and without repeats (empty: an error).
    pub fn new(list: impl IntoIterator<Item = usize>) -> Result<Self, CpuSetError> {
        let mut v: Vec<usize> = list.into_iter().collect();
        v.sort_unstable();
        v.dedup();
        if v.is_empty() {
            return Err(CpuSetError::Empty);
        }
        Ok(Self(v))
    }

    /// Parse `taskset -c` syntax: numbers and ranges separated by commas.
    pub fn parse(text: &str) -> Result<Self, CpuSetError> {
        let syntax = |why: String| CpuSetError::Syntax { text: text.into(), why };
        let mut cpus = Vec::new();
        for part in text.split(',').map(str::trim) {
            let num = |s: &str| s.trim().parse::<usize>().map_err(|_| syntax(format!("'{s}' is not a CPU number")));
            match part.split_once('-') {
                Some((a, b)) => {
                    let (a, b) = (num(a)?, num(b)?);
                    if b < a {
                        return Err(syntax(format!("the range {a}-{b} runs backwards")));
                    }
                    cpus.extend(a..=b);
                }
                None => cpus.push(num(part)?),
            }
        }
        Self::new(cpus)
    }

    pub fn cpus(&self) -> &[usize] {
        &self.0
    }

    /// The CPUs the calling thread may run on now (its affinity mask).
    pub fn allowed() -> Result<Self, CpuSetError> {
        // SAFETY: `cpu_set_t` is plain data; `sched_getaffinity` writes at most its size.
        let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
        let rc = unsafe { libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) };
        if rc != 0 {
            let why = std::io::Error::last_os_error().to_string();
            return Err(CpuSetError::Set { set: Self::default(), why: format!("reading the affinity: {why}") });
        }
        Self::new((0..libc::CPU_SETSIZE as usize).filter(|&c| unsafe { libc::CPU_ISSET(c, &set) }))
    }

    /// An error naming the first CPU of this set that the calling thread may not use.
    pub fn check_available(&self) -> Result<(), CpuSetError> {
        let allowed = Self::allowed()?;
        match self.0.iter().find(|c| !allowed.0.contains(c)) {
            Some(&cpu) => Err(CpuSetError::Unavailable { cpu, allowed }),
            None => Ok(()),
        }
    }

    /// The kernel's form of this set, made before a `fork` so that the child only has
    /// to pass it to [`apply_raw`].
    pub fn to_raw(&self) -> Result<libc::cpu_set_t, CpuSetError> {
        // SAFETY: as in `allowed`.
        let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
        for &c in &self.0 {
            if c >= libc::CPU_SETSIZE as usize {
                return Err(CpuSetError::Unavailable { cpu: c, allowed: Self::allowed()? });
            }
            unsafe { libc::CPU_SET(c, &mut set) };
        }
        Ok(set)
    }

    /// Pin the calling thread (and what it starts afterwards) to this set.
    pub fn apply(&self) -> Result<(), CpuSetError> {
        self.check_available()?;
        apply_raw(&self.to_raw()?).map_err(|e| CpuSetError::Set { set: self.clone(), why: e.to_string() })
    }
}

/// `sched_setaffinity` for the calling thread: one system call, safe between `fork` and
/// `exec`.
pub fn apply_raw(set: &libc::cpu_set_t) -> std::io::Result<()> {
    // SAFETY: `set` is a valid, initialised `cpu_set_t` of the size passed.
    if unsafe { libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), set) } != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(())
}

/// `0-2,5`: ranges folded, as the kernel prints them.
impl fmt::Display for CpuSet {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut i = 0;
        let mut first = true;
        while i < self.0.len() {
            let mut j = i;
            while j + 1 < self.0.len() && self.0[j + 1] == self.0[j] + 1 {
                j += 1;
            }
            if !first {
                f.write_str(",")?;
            }
            first = false;
            if j > i {
                write!(f, "{}-{}", self.0[i], self.0[j])?;
            } else {
                write!(f, "{}", self.0[i])?;
            }
            i = j + 1;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lists_parse_as_taskset_takes_them_and_print_folded() {
        let s = CpuSet::parse("3, 0-1,1").unwrap();
        assert_eq!(s.cpus(), &[0, 1, 3]);
        assert_eq!(s.to_string(), "0-1,3");
        for bad in ["", "a", "2-1", "1-", "-3", "1,,2"] {
            let e = CpuSet::parse(bad).unwrap_err().to_string();
            assert!(e.contains("CPU list"), "{bad}: {e}");
        }
        assert!(matches!(CpuSet::new([]), Err(CpuSetError::Empty)));
    }

    #[test]
    fn a_thread_pins_to_an_allowed_cpu_and_a_missing_cpu_is_named() {
        let allowed = CpuSet::allowed().unwrap();
        let last = *allowed.cpus().last().unwrap();
        std::thread::spawn(move || {
            let one = CpuSet::new([last]).unwrap();
            one.apply().unwrap();
            assert_eq!(CpuSet::allowed().unwrap(), one);
        })
        .join()
        .unwrap();
        // This thread was not pinned by the other one.
        assert_eq!(CpuSet::allowed().unwrap(), allowed);
        let e = CpuSet::new([4095]).unwrap().apply().unwrap_err().to_string();
        assert!(e.contains("CPU 4095 is not one this process may run on") && e.contains(&allowed.to_string()), "{e}");
    }
}
