//! File systems PID 1 mounts: the kernel's pseudo file systems, the boot
//! partition (read-only) and the data partition (read-write, checked, and
//! recreated from a pristine template when blank or unreadable).
//!
//! There is no `fsck` on the image. The data partition's check is the
//! kernel's: mounting ext4 validates the superblock and metadata checksums
//! and replays the journal; a write probe then proves it is writable. A
//! partition that fails either is overwritten with the empty ext4 image
//! kept on the root (`data.template`), which squashfs stores compressed.
//! Before that, the parameters are salvaged if they can be: a power cut can
//! leave the journal torn (the kernel then refuses the mount), while the
//! file system without the journal still holds the store as last
//! checkpointed, CRC-checked like any other.

use super::config::{DataPartition, Partition};
use crate::params::{ParamLayer, Store};
use nix::errno::Errno;
use nix::mount::{mount, umount2, MntFlags, MsFlags};
use std::fmt;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// A mount that failed.
#[derive(Debug)]
pub struct MountError {
    pub what: String,
    pub target: PathBuf,
    pub errno: Errno,
}

impl fmt::Display for MountError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "mounting {} on {}: {}",
            self.what,
            self.target.display(),
            self.errno
        )
    }
}

impl std::error::Error for MountError {}

fn mount_one(
    source: &str,
    target: &Path,
    fstype: &str,
    flags: MsFlags,
    data: &str,
) -> Result<(), MountError> {
    let data = (!data.is_empty()).then_some(data);
    mount(Some(source), target, Some(fstype), flags, data).map_err(|errno| MountError {
        what: format!("{source} ({fstype})"),
        target: target.to_path_buf(),
        errno,
    })
}

/// Whether something is mounted on `target` (per /proc/self/mounts).
pub fn is_mounted(target: &Path) -> bool {
    let Ok(table) = std::fs::read_to_string("/proc/self/mounts") else {
        return false;
    };
    let target = target.to_string_lossy();
    table
        .lines()
        .any(|line| line.split_whitespace().nth(1) == Some(target.as_ref()))
}

/// Mounts /proc, /sys, /dev (devtmpfs), /tmp and /run; ones already
/// mounted (e.g. /dev carried over from the first stage) are kept.
pub fn mount_kernel_filesystems() -> Vec<MountError> {
    let secure = MsFlags::MS_NOSUID | MsFlags::MS_NODEV | MsFlags::MS_NOEXEC;
    let table: [(&str, &str, &str, MsFlags, &str); 5] = [
        ("proc", "/proc", "proc", secure, ""),
        ("sysfs", "/sys", "sysfs", secure, ""),
        (
            "devtmpfs",
            "/dev",
            "devtmpfs",
            MsFlags::MS_NOSUID,
            "mode=0755",
        ),
        ("tmpfs", "/tmp", "tmpfs", secure, "mode=1777,size=16m"),
        ("tmpfs", "/run", "tmpfs", secure, "mode=0755,size=4m"),
    ];
    let mut errors = Vec::new();
    for (source, target, fstype, flags, data) in table {
        let target = Path::new(target);
        // /proc is checked through itself, so it is mounted first.
        if target != Path::new("/proc") && is_mounted(target) {
            continue;
        }
        match mount_one(source, target, fstype, flags, data) {
            Ok(()) => {}
            Err(error) if error.errno == Errno::EBUSY => {}
            Err(error) => errors.push(error),
        }
    }
    errors
}

/// Waits until `device` exists (devtmpfs creates nodes as drivers probe).
pub fn wait_for_device(device: &Path, timeout: Duration) -> bool {
    let deadline = Instant::now() + timeout;
    while !device.exists() {
        if Instant::now() >= deadline {
            return false;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    true
}

/// Mounts the boot partition read-only.
pub fn mount_boot(boot: &Partition) -> Result<(), MountError> {
    let flags = MsFlags::MS_RDONLY | MsFlags::MS_NOSUID | MsFlags::MS_NODEV | MsFlags::MS_NOEXEC;
    mount_one(
        &boot.device.to_string_lossy(),
        &boot.mount_point,
        &boot.fstype,
        flags,
        &boot.options,
    )
}

/// How the data partition came up.
#[derive(Debug, PartialEq, Eq)]
pub enum DataState {
    /// Mounted and writable as it was.
    Mounted,
    /// It was blank or unreadable (the reason) and was recreated, empty
    /// but for the parameters salvaged from it (`kept`).
    Recreated {
        /// Why it was recreated.
        reason: String,
        /// Whether the parameters were salvaged.
        kept: bool,
    },
    /// It could not be used even after recreating it (the reason): data
    /// lives in RAM until the next boot.
    InRam(String),
}

/// Why the data partition was not usable as it was.
#[derive(Debug)]
enum Unusable {
    /// Worth recreating: no or a damaged file system.
    Damaged(String),
    /// Recreating would not help (device missing, driver missing).
    Absent(String),
}

fn data_flags() -> MsFlags {
    MsFlags::MS_NOATIME | MsFlags::MS_NOSUID | MsFlags::MS_NODEV | MsFlags::MS_NOEXEC
}

fn try_data(data: &DataPartition) -> Result<(), Unusable> {
    let part = &data.partition;
    let options = if part.options.is_empty() {
        "errors=remount-ro"
    } else {
        part.options.as_str()
    };
    match mount_one(
        &part.device.to_string_lossy(),
        &part.mount_point,
        &part.fstype,
        data_flags(),
        options,
    ) {
        Ok(()) => {}
        Err(e)
            if matches!(
                e.errno,
                Errno::ENOENT | Errno::ENXIO | Errno::ENODEV | Errno::ENOTBLK
            ) =>
        {
            return Err(Unusable::Absent(e.to_string()))
        }
        Err(e) => return Err(Unusable::Damaged(e.to_string())),
    }
    if let Err(error) = write_probe(&part.mount_point) {
        let _ = umount2(&part.mount_point, MntFlags::MNT_DETACH);
        return Err(Unusable::Damaged(format!(
            "{} is mounted but not writable: {error}",
            part.device.display()
        )));
    }
    Ok(())
}

/// The parameter store of a damaged data partition, read with the file
/// system mounted read-only without its journal (`noload`); `None` when
/// that does not mount or holds no valid store.
fn salvage_params(part: &Partition) -> Option<ParamLayer> {
    let flags = data_flags() | MsFlags::MS_RDONLY;
    let device = part.device.to_string_lossy();
    mount_one(&device, &part.mount_point, &part.fstype, flags, "noload").ok()?;
    let loaded = Store::new(&part.mount_point).load();
    if umount2(&part.mount_point, MntFlags::empty()).is_err() {
        // Still mounted: rewriting the device under it is not safe.
        return None;
    }
    match loaded {
        Ok(Some((stored, _))) => Some(stored),
        _ => None,
    }
}

/// Writes, syncs and removes a small file: proves the file system takes writes.
fn write_probe(dir: &Path) -> std::io::Result<()> {
    let path = dir.join(".write-probe");
    let mut file = File::create(&path)?;
    file.write_all(b"piflow")?;
    file.sync_all()?;
    std::fs::remove_file(&path)?;
    File::open(dir)?.sync_all()
}

/// Bytes of the template written and synced at a time: each is progress
/// that the caller can report (PID 1 feeds the watchdog), so that a slow
/// card cannot make a long write look like a hang.
pub const TEMPLATE_CHUNK: usize = 1 << 20;

/// Overwrites `device` with the template image, [`TEMPLATE_CHUNK`] bytes
/// at a time, each synced to the device before `progress` is called.
pub fn write_template(
    template: &Path,
    device: &Path,
    progress: &mut dyn FnMut(),
) -> std::io::Result<u64> {
    let mut source = File::open(template)?;
    let length = source.metadata()?.len();
    let mut target = OpenOptions::new().write(true).open(device)?;
    let capacity = std::io::Seek::seek(&mut target, std::io::SeekFrom::End(0))?;
    if capacity != 0 && capacity < length {
        return Err(std::io::Error::other(format!(
            "template is {length} bytes but {} has only {capacity}",
            device.display()
        )));
    }
    std::io::Seek::rewind(&mut target)?;
    let mut chunk = vec![0u8; TEMPLATE_CHUNK];
    let mut written = 0;
    loop {
        let n = std::io::Read::read(&mut source, &mut chunk)?;
        if n == 0 {
            break;
        }
        target.write_all(&chunk[..n])?;
        target.sync_data()?;
        written += n as u64;
        progress();
    }
    target.sync_all()?;
    Ok(written)
}

/// Mounts the data partition; recreates it when blank or damaged; as the
/// last resort mounts a tmpfs in its place so the sensor keeps working.
/// `progress` is called as the recreation advances (see [`write_template`]).
pub fn mount_data(data: &DataPartition, wait: Duration, progress: &mut dyn FnMut()) -> DataState {
    let part = &data.partition;
    let reason = if !wait_for_device(&part.device, wait) {
        Unusable::Absent(format!("{} did not appear", part.device.display()))
    } else {
        match try_data(data) {
            Ok(()) => return DataState::Mounted,
            Err(unusable) => unusable,
        }
    };
    let reason = match reason {
        Unusable::Absent(reason) => reason,
        Unusable::Damaged(reason) => {
            let salvaged = salvage_params(part);
            match write_template(&data.template, &part.device, progress) {
                Err(error) => format!(
                    "{reason}; recreating from {} failed: {error}",
                    data.template.display()
                ),
                Ok(_) => match try_data(data) {
                    Ok(()) => {
                        let store = Store::new(&part.mount_point);
                        let kept = salvaged.is_some_and(|stored| store.save(&stored).is_ok());
                        return DataState::Recreated { reason, kept };
                    }
                    Err(Unusable::Absent(again) | Unusable::Damaged(again)) => {
                        format!("{reason}; still unusable after recreating it: {again}")
                    }
                },
            }
        }
    };
    let ram = mount_one(
        "tmpfs",
        &part.mount_point,
        "tmpfs",
        data_flags(),
        "mode=0755,size=8m",
    );
    match ram {
        Ok(()) => DataState::InRam(reason),
        Err(error) => DataState::InRam(format!("{reason}; {error}")),
    }
}

/// Flushes and detaches the data partition before a reboot or power-off.
pub fn release_data(mount_point: &Path) {
    nix::unistd::sync();
    if umount2(mount_point, MntFlags::empty()).is_err() {
        let _ = mount(
            None::<&str>,
            mount_point,
            None::<&str>,
            MsFlags::MS_REMOUNT | MsFlags::MS_RDONLY,
            None::<&str>,
        );
    }
    nix::unistd::sync();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn template_is_copied_and_synced() {
        let dir = tempfile::tempdir().unwrap();
        let template = dir.path().join("data.ext4");
        let device = dir.path().join("device");
        let image: Vec<u8> = (0..10_000u32).map(|i| (i % 251) as u8).collect();
        std::fs::write(&template, &image).unwrap();
        std::fs::write(&device, vec![0xEEu8; 12_000]).unwrap();
        let mut chunks = 0;
        let copied = write_template(&template, &device, &mut || chunks += 1).unwrap();
        assert_eq!(copied, 10_000);
        assert_eq!(chunks, 1);
        let written = std::fs::read(&device).unwrap();
        assert_eq!(&written[..10_000], &image[..]);
        assert_eq!(written.len(), 12_000);
    }

    #[test]
    fn a_large_template_reports_progress_after_every_synced_chunk() {
        let dir = tempfile::tempdir().unwrap();
        let template = dir.path().join("data.ext4");
        let device = dir.path().join("device");
        let length = 2 * TEMPLATE_CHUNK + 1000;
        let image: Vec<u8> = (0..length).map(|i| (i % 253) as u8).collect();
        std::fs::write(&template, &image).unwrap();
        // 0xFF is no byte of the image: the matching prefix is what was written.
        std::fs::write(&device, vec![0xFFu8; length]).unwrap();
        let mut prefixes = Vec::new();
        let mut progress = || {
            let now = std::fs::read(&device).unwrap();
            prefixes.push(now.iter().zip(&image).take_while(|(a, b)| a == b).count());
        };
        write_template(&template, &device, &mut progress).unwrap();
        assert_eq!(prefixes, [TEMPLATE_CHUNK, 2 * TEMPLATE_CHUNK, length]);
        assert_eq!(std::fs::read(&device).unwrap(), image);
    }

    #[test]
    fn template_larger_than_the_device_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let template = dir.path().join("data.ext4");
        let device = dir.path().join("device");
        std::fs::write(&template, vec![1u8; 2000]).unwrap();
        std::fs::write(&device, vec![0u8; 1000]).unwrap();
        let error = write_template(&template, &device, &mut || {})
            .unwrap_err()
            .to_string();
        assert!(error.contains("only 1000"), "{error}");
        assert_eq!(std::fs::read(&device).unwrap(), vec![0u8; 1000]);
    }

    #[test]
    fn write_probe_leaves_nothing_behind() {
        let dir = tempfile::tempdir().unwrap();
        write_probe(dir.path()).unwrap();
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
        assert!(write_probe(&dir.path().join("missing")).is_err());
    }
}
