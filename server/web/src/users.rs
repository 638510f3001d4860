//! Operator accounts: a TOML file of names, roles and Argon2id password hashes.
//!
//! ```toml
//! [[users]]
//! name = "operator"
//! role = "operator"
//! password_hash = "$argon2id$v=19$m=19456,t=2,p=1$..."
//! ```
//!
//! `scoopnet users add NAME --role viewer|operator` (password from stdin) and `scoopnet users
//! list` manage it; on a first start without the file, `serve` creates an `operator` account
//! with a random password and logs it once.

use std::path::Path;

use anyhow::Context as _;
use argon2::Argon2;
use argon2::password_hash::{PasswordHash, PasswordHasher, PasswordVerifier, SaltString};
use serde::{Deserialize, Serialize};

/// What an account may do: viewers see everything, operators also change things.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    Viewer,
    Operator,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct User {
    pub name: String,
    pub role: Role,
    /// PHC string (Argon2id).
    pub password_hash: String,
}

/// The users file.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Users {
    #[serde(default)]
    pub users: Vec<User>,
}

/// The users file as the server last read it, read again whenever the file changes: every
/// request checks its account's current role here, so a demotion or removal in `users.toml`
/// takes effect at once, not when the session expires.
pub struct Accounts {
    path: std::path::PathBuf,
    cached: std::sync::Mutex<Option<(std::time::SystemTime, u64, Users)>>,
}

impl Accounts {
    pub fn new(path: std::path::PathBuf) -> Self {
        Self {
            path,
            cached: std::sync::Mutex::new(None),
        }
    }

    /// The current role of `name`; `None` once the account is gone (or the file unreadable).
    pub fn role_of(&self, name: &str) -> Option<Role> {
        self.current(name).map(|(role, _)| role)
    }

    /// The current role of `name` and a fingerprint of its password hash (which changes with
    /// the password: a session carries the fingerprint it was made with, so a new password
    /// ends every older session).
    pub fn current(&self, name: &str) -> Option<(Role, String)> {
        let meta = std::fs::metadata(&self.path).ok()?;
        let stamp = (meta.modified().ok()?, meta.len());
        let mut cached = self.cached.lock().expect("accounts");
        let fresh = cached
            .as_ref()
            .is_some_and(|(modified, len, _)| (*modified, *len) == stamp);
        if !fresh {
            let users = Users::load(&self.path).ok().flatten()?;
            *cached = Some((stamp.0, stamp.1, users));
        }
        let (_, _, users) = cached.as_ref()?;
        users
            .users
            .iter()
            .find(|u| u.name == name)
            .map(|u| (u.role, credential_fingerprint(&u.password_hash)))
    }
}

/// A short fingerprint of a password hash (BLAKE2s, hex): what a session remembers of the
/// password it was opened with, without holding anything that checks a password.
pub fn credential_fingerprint(password_hash: &str) -> String {
    use blake2::Digest as _;
    blake2::Blake2s256::digest(password_hash.as_bytes())[..12]
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Shortest password accepted.
pub const MIN_PASSWORD_CHARS: usize = 10;

fn hash(password: &str) -> anyhow::Result<String> {
    let mut salt = [0u8; 16];
    getrandom::fill(&mut salt).map_err(|e| anyhow::anyhow!("no OS randomness: {e}"))?;
    let salt = SaltString::encode_b64(&salt).map_err(|e| anyhow::anyhow!("salt: {e}"))?;
    Ok(Argon2::default()
        .hash_password(password.as_bytes(), &salt)
        .map_err(|e| anyhow::anyhow!("hashing: {e}"))?
        .to_string())
}

/// A random password of 20 characters from an unambiguous alphabet.
pub fn random_password() -> anyhow::Result<String> {
    const ALPHABET: &[u8] = b"abcdefghjkmnpqrstuvwxyzABCDEFGHJKMNPQRSTUVWXYZ23456789";
    let mut bytes = [0u8; 20];
    getrandom::fill(&mut bytes).map_err(|e| anyhow::anyhow!("no OS randomness: {e}"))?;
    // 256 is not a multiple of the alphabet's 55 letters; the bias (under 2 %) is harmless
    // for a one-time password this long.
    Ok(bytes
        .iter()
        .map(|b| ALPHABET[usize::from(*b) % ALPHABET.len()] as char)
        .collect())
}

impl Users {
    /// Reads the file; `Ok(None)` when it does not exist.
    pub fn load(path: &Path) -> anyhow::Result<Option<Self>> {
        let text = match std::fs::read_to_string(path) {
            Ok(text) => text,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
        };
        let users: Users = toml::from_str(&text)
            .with_context(|| format!("parsing users file {}", path.display()))?;
        for user in &users.users {
            PasswordHash::new(&user.password_hash).map_err(|e| {
                anyhow::anyhow!(
                    "{}: user {:?}: bad password_hash: {e}",
                    path.display(),
                    user.name
                )
            })?;
        }
        Ok(Some(users))
    }

    /// Writes the file atomically (a temporary file renamed over it), readable by its owner
    /// only.
    pub fn save(&self, path: &Path) -> anyhow::Result<()> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        let text = toml::to_string(self)?;
        scoopnet_world::files::write_atomic(
            path,
            text.as_bytes(),
            scoopnet_world::files::Access::Secret,
        )
        .with_context(|| format!("writing {}", path.display()))
    }

    /// Adds an account (or replaces its password and role when `replace`).
    pub fn add(
        &mut self,
        name: &str,
        role: Role,
        password: &str,
        replace: bool,
    ) -> anyhow::Result<()> {
        anyhow::ensure!(
            !name.is_empty()
                && name.len() <= 32
                && name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.'),
            "user name {name:?}: 1 to 32 letters, digits, '-', '_' or '.'"
        );
        anyhow::ensure!(
            password.chars().count() >= MIN_PASSWORD_CHARS,
            "the password must have at least {MIN_PASSWORD_CHARS} characters"
        );
        let user = User {
            name: name.to_string(),
            role,
            password_hash: hash(password)?,
        };
        match self.users.iter_mut().find(|u| u.name == name) {
            Some(existing) if replace => *existing = user,
            Some(_) => anyhow::bail!("user {name:?} exists (pass --replace to change it)"),
            None => self.users.push(user),
        }
        Ok(())
    }

    /// The account's role if the password is right. An unknown name costs the same hash
    /// computation as a known one, so timing does not reveal which names exist.
    pub fn verify(&self, name: &str, password: &str) -> Option<Role> {
        static DECOY: std::sync::OnceLock<String> = std::sync::OnceLock::new();
        let (hash, role) = match self.users.iter().find(|u| u.name == name) {
            Some(user) => (user.password_hash.as_str(), Some(user.role)),
            None => (
                DECOY
                    .get_or_init(|| hash("decoy password, never valid").unwrap_or_default())
                    .as_str(),
                None,
            ),
        };
        let parsed = PasswordHash::new(hash).ok()?;
        let ok = Argon2::default()
            .verify_password(password.as_bytes(), &parsed)
            .is_ok();
        role.filter(|_| ok)
    }

    /// On a first start: when `path` does not exist, creates it with an `operator` account
    /// and a random password, and returns that password (to be shown once).
    pub fn ensure_initial(path: &Path) -> anyhow::Result<(Self, Option<String>)> {
        if let Some(users) = Self::load(path)? {
            return Ok((users, None));
        }
        let password = random_password()?;
        let mut users = Self::default();
        users.add("operator", Role::Operator, &password, false)?;
        users.save(path)?;
        Ok((users, Some(password)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp(name: &str) -> std::path::PathBuf {
        std::env::temp_dir().join(format!("scoopnet-users-{}-{name}.toml", std::process::id()))
    }

    #[test]
    fn accounts_round_trip_and_only_the_right_password_verifies() {
        let path = temp("roundtrip");
        let _ = std::fs::remove_file(&path);
        let mut users = Users::default();
        users
            .add("ada", Role::Operator, "correct horse battery", false)
            .unwrap();
        users
            .add("bob", Role::Viewer, "staple staple staple", false)
            .unwrap();
        users.save(&path).unwrap();
        let loaded = Users::load(&path).unwrap().unwrap();
        assert_eq!(loaded, users);
        assert!(
            !std::fs::read_to_string(&path)
                .unwrap()
                .contains("correct horse")
        );
        assert_eq!(
            loaded.verify("ada", "correct horse battery"),
            Some(Role::Operator)
        );
        assert_eq!(
            loaded.verify("bob", "staple staple staple"),
            Some(Role::Viewer)
        );
        assert_eq!(loaded.verify("ada", "correct horse batterY"), None);
        assert_eq!(loaded.verify("eve", "correct horse battery"), None);
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt as _;
            let mode = std::fs::metadata(&path).unwrap().permissions().mode() & 0o777;
            assert_eq!(mode, 0o600);
        }
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn bad_names_short_passwords_duplicates_and_bad_files_are_refused() {
        let mut users = Users::default();
        assert!(
            users
                .add("", Role::Viewer, "long enough pw", false)
                .is_err()
        );
        assert!(
            users
                .add("a b", Role::Viewer, "long enough pw", false)
                .is_err()
        );
        let e = users.add("ok", Role::Viewer, "short", false).unwrap_err();
        assert!(e.to_string().contains("at least 10"), "{e}");
        users
            .add("ok", Role::Viewer, "long enough pw", false)
            .unwrap();
        assert!(
            users
                .add("ok", Role::Operator, "long enough pw", false)
                .is_err()
        );
        users
            .add("ok", Role::Operator, "another long pw", true)
            .unwrap();
        assert_eq!(users.verify("ok", "another long pw"), Some(Role::Operator));
        let path = temp("bad");
        std::fs::write(
            &path,
            "[[users]]\nname = \"x\"\nrole = \"viewer\"\npassword_hash = \"nope\"\n",
        )
        .unwrap();
        let e = format!("{:#}", Users::load(&path).unwrap_err());
        assert!(e.contains("bad password_hash"), "{e}");
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn a_first_start_creates_one_operator_with_a_random_password_once() {
        let path = temp("initial");
        let _ = std::fs::remove_file(&path);
        let (users, password) = Users::ensure_initial(&path).unwrap();
        let password = password.expect("a new password on the first start");
        assert_eq!(password.len(), 20);
        assert_eq!(users.verify("operator", &password), Some(Role::Operator));
        let (again, none) = Users::ensure_initial(&path).unwrap();
        assert!(none.is_none(), "the password is shown only once");
        assert_eq!(again, users);
        assert_ne!(random_password().unwrap(), random_password().unwrap());
        std::fs::remove_file(&path).unwrap();
    }
}
