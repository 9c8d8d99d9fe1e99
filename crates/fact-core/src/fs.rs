use std::io::Write;
use std::path::Path;

/// Writes `bytes` to `path` through a temporary file in the same folder (flushed to disk) and a
/// rename, so a reader sees the old file or the new one, never half of one. Creates the folder.
pub fn atomic_write(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    let tmp = path.with_extension(format!(
        "{}.tmp{}",
        path.extension().and_then(|e| e.to_str()).unwrap_or(""),
        std::process::id()
    ));
    {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path)
}

/// Whether process `pid` may be running: this process, or (on Linux) one listed in `/proc`.
/// Elsewhere it cannot be told, and every pid counts as running, so nothing another process
/// may still be writing is removed or taken over.
pub fn process_running(pid: u32) -> bool {
    pid == std::process::id()
        || !cfg!(target_os = "linux")
        || Path::new("/proc").join(pid.to_string()).exists()
}

/// Removes the temporary files [`atomic_write`] left in `dir` when a process was killed
/// mid-write (`NAME.EXT.tmp<pid>`), those of processes no longer running
/// ([`process_running`]). Returns how many were removed. A missing folder holds none.
pub fn remove_stale_temps(dir: &Path) -> std::io::Result<usize> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(0),
        Err(e) => return Err(e),
    };
    let mut removed = 0;
    for entry in entries {
        let entry = entry?;
        let name = entry.file_name();
        let Some(pid) = name.to_str().and_then(temp_pid) else {
            continue;
        };
        if !process_running(pid) && entry.file_type()?.is_file() {
            std::fs::remove_file(entry.path())?;
            removed += 1;
        }
    }
    Ok(removed)
}

/// The writer's pid of an [`atomic_write`] temporary file name (`x.json.tmp1234`).
fn temp_pid(name: &str) -> Option<u32> {
    let (_, digits) = name.rsplit_once(".tmp")?;
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

/// The machine's memory in bytes (`MemTotal` of `/proc/meminfo`), None where it cannot be
/// read: the bound for sizes that come from files.
pub fn machine_memory_bytes() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemTotal:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    kib.checked_mul(1024)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stale_temps_of_dead_writers_are_removed_and_nothing_else() {
        let dir = std::env::temp_dir().join(format!("fact-temps-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mine = format!("checkpoint.safetensors.tmp{}", std::process::id());
        // Pid 4_000_000_000 is above Linux's pid limit: never a running process.
        let names = [
            "checkpoint.safetensors.tmp4000000000",
            "summary.json.tmp4000000001",
            mine.as_str(),
            "checkpoint.safetensors",
            "notes.tmp",
            "a.tmpx12",
        ];
        for n in names {
            std::fs::write(dir.join(n), b"x").unwrap();
        }
        assert_eq!(remove_stale_temps(&dir).unwrap(), 2);
        let mut left: Vec<String> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
            .collect();
        left.sort();
        let mut want = vec![
            mine.clone(),
            "a.tmpx12".into(),
            "checkpoint.safetensors".into(),
            "notes.tmp".into(),
        ];
        want.sort();
        assert_eq!(left, want);
        assert_eq!(remove_stale_temps(&dir.join("missing")).unwrap(), 0);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

/// A lock file naming the pid of the process that holds it, so that two processes never write
/// one folder at once (a collection's staging area, an evaluation's rollout log). Removed when
/// dropped, if it is still this process's. A lock whose process is gone (killed) is taken over.
#[derive(Debug)]
pub struct PidLock {
    path: std::path::PathBuf,
}

/// Why a [`PidLock`] was not taken.
#[derive(Debug)]
pub enum LockError {
    /// Another live process holds it.
    Held {
        /// Its pid.
        pid: u32,
    },
    /// The lock file could not be read, written or removed.
    Io(std::io::Error),
}

impl PidLock {
    /// Take the lock at `path` (its folder must exist).
    pub fn take(path: &Path) -> Result<Self, LockError> {
        let me = std::process::id();
        loop {
            match std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(path)
            {
                Ok(mut f) => {
                    write!(f, "{me}").map_err(LockError::Io)?;
                    return Ok(Self {
                        path: path.to_path_buf(),
                    });
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                    match Self::holder(path) {
                        Some(pid) if pid != me && process_running(pid) => {
                            return Err(LockError::Held { pid });
                        }
                        // Ours, or stale (its process was killed, or it is half written).
                        _ => match std::fs::remove_file(path) {
                            Ok(()) => {}
                            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                            Err(e) => return Err(LockError::Io(e)),
                        },
                    }
                }
                Err(e) => return Err(LockError::Io(e)),
            }
        }
    }

    /// The pid a lock file names.
    pub fn holder(path: &Path) -> Option<u32> {
        std::fs::read_to_string(path).ok()?.trim().parse().ok()
    }
}

impl Drop for PidLock {
    fn drop(&mut self) {
        if Self::holder(&self.path) == Some(std::process::id()) {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}
