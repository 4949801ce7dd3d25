//! The ground link's configuration file (the manifest's `run.ground_link`, or `omav up
//! --ground-link`): which vehicle it is, where it listens, who may connect and who may
//! command, and which topics go to the ground at what rate. Read and checked once, before
//! the loop, into [`LinkConfig`]; an error names the file and the key.

use serde::Deserialize;
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};

/// The most topics one link sends (every topic of the set fits).
pub const MAX_LINK_TOPICS: usize = 32;
/// The most users of a dictionary.
pub const MAX_USERS: usize = 64;
/// A topic's highest rate over the link (Hz): the link is for watching, not for control.
pub const MAX_TOPIC_HZ: f64 = 200.0;

/// Why a link configuration or a credentials file was not taken.
#[derive(Debug, thiserror::Error)]
pub enum LinkConfigError {
    /// The file could not be read.
    #[error("{file}: {io}")]
    Read { file: PathBuf, io: std::io::Error },
    /// The file is not the format (TOML with these keys), at a key.
    #[error("{file}: key `{key}`: {why}")]
    Key { file: PathBuf, key: String, why: String },
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct LinkFile {
    /// The vehicle's name: the second segment of every key (`omav/<vehicle>/...`).
    vehicle: String,
    /// Zenoh endpoints the link listens on (`tcp/ADDRESS:PORT`).
    listen: Vec<String>,
    /// The user:password dictionary (one `user:password` a line, mode 0600; relative to this
    /// file). Zenoh's usrpwd authentication: a peer without a user of it is refused.
    users: String,
    /// The users who may command (`omav ctl --remote`); every other user only watches.
    operators: Vec<String>,
    /// The scene's standard channels (TF, poses, wrenches, markers) to the ground at most at
    /// this rate (Hz); 0: not sent.
    scene_hz: f64,
    /// The topics sent, each at most at its rate.
    topic: Vec<TopicFile>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct TopicFile {
    name: String,
    rate_hz: f64,
}

/// A topic the link sends, at most once every `period_ns`.
#[derive(Debug, Clone, PartialEq)]
pub struct LinkTopic {
    pub name: String,
    pub rate_hz: f64,
    pub period_ns: u64,
}

/// The checked configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct LinkConfig {
    /// The file it came from.
    pub file: PathBuf,
    pub vehicle: String,
    pub listen: Vec<String>,
    /// The dictionary file, absolute.
    pub users_file: PathBuf,
    /// Its user names (never the passwords: Zenoh reads those itself).
    pub users: Vec<String>,
    pub operators: Vec<String>,
    pub scene_hz: f64,
    pub topics: Vec<LinkTopic>,
}

/// Is `s` one key segment of ours: lower-case letters, digits, `-` and `_`, 1 to 32 of them?
pub fn is_name(s: &str) -> bool {
    (1..=32).contains(&s.len()) && s.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-' || b == b'_')
}

/// A secret file's mode: no bit for the group or others.
fn check_private(file: &Path, key: &str, meta: &std::fs::Metadata) -> Result<(), LinkConfigError> {
    let mode = meta.permissions().mode() & 0o777;
    if mode & 0o077 != 0 {
        return Err(LinkConfigError::Key { file: file.to_path_buf(), key: key.into(), why: format!("mode {mode:o}: a secret must be readable by its owner only (chmod 600)") });
    }
    Ok(())
}

/// The `user:password` lines of a dictionary or a credentials file, checked (no empty user
/// or password, no `:` in a user, no duplicate user).
fn read_pairs(file: &Path, key: &str, max: usize) -> Result<Vec<(String, String)>, LinkConfigError> {
    let bad = |why: String| LinkConfigError::Key { file: file.to_path_buf(), key: key.into(), why };
    let meta = std::fs::symlink_metadata(file).map_err(|source| LinkConfigError::Read { file: file.to_path_buf(), io: source })?;
    if !meta.is_file() {
        return Err(bad("not a regular file (a link to one is not taken)".into()));
    }
    check_private(file, key, &meta)?;
    let text = std::fs::read_to_string(file).map_err(|source| LinkConfigError::Read { file: file.to_path_buf(), io: source })?;
    let mut out: Vec<(String, String)> = Vec::new();
    for (i, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let Some((u, p)) = line.split_once(':') else {
            return Err(bad(format!("line {}: not `user:password`", i + 1)));
        };
        if !is_name(u) || p.is_empty() {
            return Err(bad(format!("line {}: a user is 1-32 of a-z 0-9 - _, and a password is not empty", i + 1)));
        }
        if out.iter().any(|(x, _)| x == u) {
            return Err(bad(format!("line {}: user `{u}` twice", i + 1)));
        }
        out.push((u.to_string(), p.to_string()));
    }
    if out.is_empty() || out.len() > max {
        return Err(bad(format!("{} users: 1 to {max}", out.len())));
    }
    Ok(out)
}

/// A ground tool's credentials (`--credentials FILE`): one `user:password` line, mode 0600.
pub fn read_credentials(file: &Path) -> Result<(String, String), LinkConfigError> {
    let mut pairs = read_pairs(file, "credentials", 1)?;
    Ok(pairs.remove(0))
}

/// Reads and checks a link configuration. `topic_names` are the set's topics (a link topic
/// must be one of them).
pub fn load(file: &Path, topic_names: &[&str]) -> Result<LinkConfig, LinkConfigError> {
    let text = std::fs::read_to_string(file).map_err(|source| LinkConfigError::Read { file: file.to_path_buf(), io: source })?;
    let de = toml::Deserializer::parse(&text).map_err(|e| LinkConfigError::Key { file: file.to_path_buf(), key: "(file)".into(), why: e.to_string() })?;
    let f: LinkFile = serde_path_to_error::deserialize(de).map_err(|e| LinkConfigError::Key { file: file.to_path_buf(), key: e.path().to_string(), why: e.inner().message().to_string() })?;
    let key = |k: &str, why: String| LinkConfigError::Key { file: file.to_path_buf(), key: k.into(), why };
    if !is_name(&f.vehicle) {
        return Err(key("vehicle", format!("`{}`: 1-32 of a-z 0-9 - _ (it is a key segment)", f.vehicle)));
    }
    if f.listen.is_empty() {
        return Err(key("listen", "at least one endpoint".into()));
    }
    for (i, e) in f.listen.iter().enumerate() {
        let ok = e.strip_prefix("tcp/").and_then(|a| a.rsplit_once(':')).is_some_and(|(h, p)| !h.is_empty() && p.parse::<u16>().is_ok_and(|p| p > 0));
        if !ok {
            return Err(key(&format!("listen[{i}]"), format!("`{e}`: a TCP endpoint, tcp/ADDRESS:PORT (the only transport this build has)")));
        }
    }
    let users_file = file.parent().unwrap_or(Path::new(".")).join(&f.users);
    let users_file = std::path::absolute(&users_file).map_err(|source| LinkConfigError::Read { file: users_file.clone(), io: source })?;
    let users: Vec<String> = match read_pairs(&users_file, "users", MAX_USERS) {
        Ok(p) => p.into_iter().map(|(u, _)| u).collect(),
        Err(LinkConfigError::Read { io, .. }) if io.kind() == std::io::ErrorKind::NotFound => {
            return Err(key("users", format!("{} does not exist: `omav link-user {} operator --credentials operator.cred` makes it", users_file.display(), users_file.display())));
        }
        Err(e) => return Err(e),
    };
    for (i, o) in f.operators.iter().enumerate() {
        if !users.contains(o) {
            return Err(key(&format!("operators[{i}]"), format!("`{o}` is not a user of {}", users_file.display())));
        }
    }
    if !(f.scene_hz == 0.0 || (f.scene_hz > 0.0 && f.scene_hz <= MAX_TOPIC_HZ)) {
        return Err(key("scene_hz", format!("{}: 0 (off) or in (0, {MAX_TOPIC_HZ}] Hz", f.scene_hz)));
    }
    if f.topic.len() > MAX_LINK_TOPICS {
        return Err(key("topic", format!("{} topics: at most {MAX_LINK_TOPICS}", f.topic.len())));
    }
    let mut topics: Vec<LinkTopic> = Vec::with_capacity(f.topic.len());
    for (i, t) in f.topic.iter().enumerate() {
        if !topic_names.contains(&t.name.as_str()) {
            return Err(key(&format!("topic[{i}].name"), format!("no topic `{}` (`omav topics` lists them)", t.name)));
        }
        if topics.iter().any(|x| x.name == t.name) {
            return Err(key(&format!("topic[{i}].name"), format!("`{}` twice", t.name)));
        }
        if !(t.rate_hz > 0.0 && t.rate_hz <= MAX_TOPIC_HZ) {
            return Err(key(&format!("topic[{i}].rate_hz"), format!("{}: in (0, {MAX_TOPIC_HZ}] Hz", t.rate_hz)));
        }
        topics.push(LinkTopic { name: t.name.clone(), rate_hz: t.rate_hz, period_ns: (1e9 / t.rate_hz) as u64 });
    }
    Ok(LinkConfig { file: file.to_path_buf(), vehicle: f.vehicle, listen: f.listen, users_file, users, operators: f.operators, scene_hz: f.scene_hz, topics })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("omav-link-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn write(path: &Path, text: &str, mode: u32) {
        std::fs::write(path, text).unwrap();
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode)).unwrap();
    }

    const GOOD: &str = "vehicle = \"omav1\"\nlisten = [\"tcp/10.0.0.1:7447\"]\nusers = \"users\"\noperators = [\"op\"]\nscene_hz = 10.0\n[[topic]]\nname = \"estimate/state\"\nrate_hz = 50.0\n";

    #[test]
    fn a_good_file_is_taken_and_every_bad_key_is_named() {
        let d = dir("cfg");
        write(&d.join("users"), "op:secret\nwatch:other\n", 0o600);
        let f = d.join("link.toml");
        write(&f, GOOD, 0o644);
        let c = load(&f, &["estimate/state"]).unwrap();
        assert_eq!((c.vehicle.as_str(), c.users.as_slice(), c.topics[0].period_ns), ("omav1", &["op".to_string(), "watch".to_string()][..], 20_000_000));
        for (bad, key) in [
            (GOOD.replace("omav1", "Omav 1"), "vehicle"),
            (GOOD.replace("tcp/10.0.0.1:7447", "udp/10.0.0.1:7447"), "listen[0]"),
            (GOOD.replace("[\"op\"]", "[\"root\"]"), "operators[0]"),
            (GOOD.replace("estimate/state", "estimate/stat"), "topic[0].name"),
            (GOOD.replace("50.0", "5000.0"), "topic[0].rate_hz"),
            (GOOD.replace("scene_hz", "scene_rate"), "scene_rate"),
        ] {
            write(&f, &bad, 0o644);
            let e = load(&f, &["estimate/state"]).unwrap_err().to_string();
            assert!(e.contains(&format!("key `{key}`")) && e.contains("link.toml"), "{key}: {e}");
        }
        // A missing dictionary says how to make one.
        write(&f, GOOD, 0o644);
        std::fs::rename(d.join("users"), d.join("users.away")).unwrap();
        let e = load(&f, &["estimate/state"]).unwrap_err().to_string();
        assert!(e.contains("key `users`") && e.contains("omav link-user"), "{e}");
        std::fs::rename(d.join("users.away"), d.join("users")).unwrap();
        // A dictionary others can read is refused, naming it.
        write(&f, GOOD, 0o644);
        write(&d.join("users"), "op:secret\n", 0o644);
        let e = load(&f, &["estimate/state"]).unwrap_err().to_string();
        assert!(e.contains("chmod 600") && e.contains("users"), "{e}");
        write(&d.join("users"), "op:\n", 0o600);
        assert!(load(&f, &["estimate/state"]).unwrap_err().to_string().contains("line 1"));
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn credentials_are_one_private_pair() {
        let d = dir("cred");
        let f = d.join("cred");
        write(&f, "op:secret\n", 0o600);
        assert_eq!(read_credentials(&f).unwrap(), ("op".to_string(), "secret".to_string()));
        write(&f, "op:secret\nb:c\n", 0o600);
        assert!(read_credentials(&f).is_err());
        write(&f, "op:secret\n", 0o640);
        assert!(read_credentials(&f).is_err());
        let _ = std::fs::remove_dir_all(&d);
    }
}
