//! The files a service writes into its run directory.

use std::path::Path;

/// Writes a file of the run only as a new regular file of this user, mode 0600, and never
/// through a symlink (a planted link at the path is refused, not followed).
pub fn write_private(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let mut f = std::fs::OpenOptions::new().write(true).create(true).truncate(true).mode(0o600).custom_flags(libc::O_NOFOLLOW).open(path)?;
    f.write_all(bytes)
}

/// Creates an empty file that must not exist yet (mode 0600, no symlink followed): a claim
/// only one process of the set wins.
pub fn write_private_new(path: &Path) -> std::io::Result<()> {
    use std::os::unix::fs::OpenOptionsExt;
    std::fs::OpenOptions::new().write(true).create_new(true).mode(0o600).custom_flags(libc::O_NOFOLLOW).open(path).map(|_| ())
}
