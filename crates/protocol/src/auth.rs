//! Pre-shared keys: parsing, and (feature `std`) loading them safely from a file or an
//! environment variable. The handshake and key schedule are in [`crate::session`].

/// Smallest accepted pre-shared key, bytes (256 bits).
pub const MIN_KEY_LEN: usize = 32;

/// Largest accepted pre-shared key, bytes.
pub const MAX_KEY_LEN: usize = 256;

/// Parses a key written as hexadecimal (whitespace ignored). Returns the number of bytes
/// written to `out`, or `None` on a malformed string or one longer than `out`.
pub fn parse_hex_key(s: &str, out: &mut [u8]) -> Option<usize> {
    let mut n = 0;
    let mut hi: Option<u8> = None;
    for c in s.bytes().filter(|c| !c.is_ascii_whitespace()) {
        let v = match c {
            b'0'..=b'9' => c - b'0',
            b'a'..=b'f' => c - b'a' + 10,
            b'A'..=b'F' => c - b'A' + 10,
            _ => return None,
        };
        match hi.take() {
            None => hi = Some(v),
            Some(h) => {
                *out.get_mut(n)? = (h << 4) | v;
                n += 1;
            }
        }
    }
    if hi.is_some() { None } else { Some(n) }
}

#[cfg(feature = "std")]
pub use keyfile::*;

#[cfg(feature = "std")]
mod keyfile {
    use super::{MAX_KEY_LEN, MIN_KEY_LEN, parse_hex_key};
    use std::path::Path;
    use std::string::String;
    use std::vec::Vec;

    /// Why a key could not be used.
    #[derive(Debug)]
    pub enum KeyError {
        /// The file could not be read.
        Read {
            /// The file.
            path: std::path::PathBuf,
            /// OS error.
            source: std::io::Error,
        },
        /// The file may be read by other users.
        Permissions {
            /// The file.
            path: std::path::PathBuf,
            /// Its permission bits.
            mode: u32,
        },
        /// Not hexadecimal, or longer than [`MAX_KEY_LEN`] bytes.
        Malformed {
            /// Where the key came from.
            source: String,
        },
        /// Shorter than [`MIN_KEY_LEN`] bytes.
        TooShort {
            /// Where the key came from.
            source: String,
            /// Its length, bytes.
            len: usize,
        },
    }

    impl core::fmt::Display for KeyError {
        fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
            match self {
                KeyError::Read { path, source } => {
                    write!(f, "key file {}: {source}", path.display())
                }
                KeyError::Permissions { path, mode } => write!(
                    f,
                    "key file {} is readable by group or others (mode {:04o}); run `chmod 600 {}`",
                    path.display(),
                    mode & 0o7777,
                    path.display()
                ),
                KeyError::Malformed { source } => write!(
                    f,
                    "key from {source}: expected an even number of hex digits (at most {} bytes)",
                    MAX_KEY_LEN
                ),
                KeyError::TooShort { source, len } => write!(
                    f,
                    "key from {source}: {len} bytes is too short (at least {MIN_KEY_LEN} bytes, {} hex digits)",
                    2 * MIN_KEY_LEN
                ),
            }
        }
    }

    impl std::error::Error for KeyError {}

    /// Parses a hex key and checks its length; `source` names it in errors.
    pub fn key_from_hex(text: &str, source: &str) -> Result<Vec<u8>, KeyError> {
        let mut buf = [0u8; MAX_KEY_LEN];
        let n = parse_hex_key(text, &mut buf).ok_or_else(|| KeyError::Malformed {
            source: source.into(),
        })?;
        if n < MIN_KEY_LEN {
            return Err(KeyError::TooShort {
                source: source.into(),
                len: n,
            });
        }
        Ok(buf[..n].to_vec())
    }

    /// Reads a hex key file, refusing one that the group or others may read.
    pub fn load_key_file(path: &Path) -> Result<Vec<u8>, KeyError> {
        use std::os::unix::fs::PermissionsExt;
        let read_err = |source| KeyError::Read {
            path: path.into(),
            source,
        };
        let meta = std::fs::metadata(path).map_err(read_err)?;
        let mode = meta.permissions().mode();
        if mode & 0o077 != 0 {
            return Err(KeyError::Permissions {
                path: path.into(),
                mode,
            });
        }
        let text = std::fs::read_to_string(path).map_err(read_err)?;
        key_from_hex(&text, &std::format!("{}", path.display()))
    }

    /// The hex key in environment variable `var`, if set.
    pub fn key_from_env(var: &str) -> Option<Result<Vec<u8>, KeyError>> {
        let v = std::env::var(var).ok()?;
        Some(key_from_hex(&v, &std::format!("${var}")))
    }

    #[cfg(test)]
    mod tests {
        use super::*;
        use std::os::unix::fs::PermissionsExt;

        #[test]
        fn key_files_must_be_private_and_long_enough() {
            let dir = std::env::temp_dir().join(std::format!("ctbot-key-{}", std::process::id()));
            std::fs::create_dir_all(&dir).expect("dir");
            let p = dir.join("psk.hex");
            std::fs::write(&p, "ab".repeat(32)).expect("write");
            std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o644)).expect("chmod");
            let e = load_key_file(&p).expect_err("0644 refused");
            let msg = std::format!("{e}");
            assert!(
                msg.contains("mode 0644")
                    && msg.contains(&std::format!("chmod 600 {}", p.display())),
                "{msg}"
            );
            std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o600)).expect("chmod");
            assert_eq!(load_key_file(&p).expect("0600 accepted"), [0xab; 32]);
            std::fs::write(&p, "ab".repeat(31)).expect("write");
            assert!(matches!(
                load_key_file(&p),
                Err(KeyError::TooShort { len: 31, .. })
            ));
            std::fs::write(&p, "xyz").expect("write");
            assert!(matches!(load_key_file(&p), Err(KeyError::Malformed { .. })));
            let _ = std::fs::remove_dir_all(&dir);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hex_keys() {
        let mut k = [0u8; 8];
        assert_eq!(parse_hex_key("de ad BE ef", &mut k), Some(4));
        assert_eq!(&k[..4], &[0xde, 0xad, 0xbe, 0xef]);
        assert_eq!(parse_hex_key("abc", &mut k), None);
        assert_eq!(parse_hex_key("zz", &mut k), None);
        assert_eq!(parse_hex_key("00112233445566778899", &mut k), None);
    }
}
