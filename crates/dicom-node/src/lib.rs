//! A DICOM storage node, as a CT scanner's console expects one: C-ECHO and C-STORE of CT
//! images over the DICOM upper layer (dicom-rs `dicom-ul`), and the store client a
//! (simulated) scanner uses to send a series.
//!
//! - [`StorageNode`]: binds a port, accepts associations (one thread each, at most
//!   [`MAX_ASSOCIATIONS`] at once), writes each instance under
//!   `out/<SeriesInstanceUID>/<SOPInstanceUID>.dcm` (owner-only permissions: patient
//!   data; written to a temporary name and renamed, so a reader never sees half a file)
//!   and, when the association is released, hands on one [`NodeEvent::Series`] per series
//!   it carried.
//! - [`store_files`] / [`echo`]: the service class user side (a scanner, a PACS).
//!
//! What is served: Verification, CT Image Storage and Enhanced CT Image Storage, in
//! implicit and explicit VR little endian. Other presentation contexts are rejected in
//! negotiation; a called AE title other than the node's, or a calling AE title outside the
//! allow-list (when one is set), rejects the association. A dataset that does not parse,
//! lacks its UIDs or does not match the command gets a failure status and nothing is
//! written; the association and the node live on.

mod client;
mod server;

pub use client::{StoreReport, echo, store_files};
pub use server::{NodeConfig, NodeEvent, NodeHandle, StorageNode, StoredSeries};

use std::path::PathBuf;

/// The Verification SOP class (C-ECHO).
pub const VERIFICATION: &str = "1.2.840.10008.1.1";
/// CT Image Storage.
pub const CT_IMAGE_STORAGE: &str = "1.2.840.10008.5.1.4.1.1.2";
/// Enhanced CT Image Storage.
pub const ENHANCED_CT_IMAGE_STORAGE: &str = "1.2.840.10008.5.1.4.1.1.2.1";
/// Implicit VR little endian (the default transfer syntax).
pub const IMPLICIT_VR_LE: &str = "1.2.840.10008.1.2";
/// Explicit VR little endian.
pub const EXPLICIT_VR_LE: &str = "1.2.840.10008.1.2.1";
/// The storage SOP classes the node accepts.
pub const STORAGE_CLASSES: [&str; 2] = [CT_IMAGE_STORAGE, ENHANCED_CT_IMAGE_STORAGE];
/// The transfer syntaxes the node accepts.
pub const TRANSFER_SYNTAXES: [&str; 2] = [EXPLICIT_VR_LE, IMPLICIT_VR_LE];
/// Associations served at once; more wait in the listen queue.
pub const MAX_ASSOCIATIONS: usize = 8;

/// C-STORE response statuses the node sends (PS3.4 B.2.3, PS3.7 C).
pub mod status {
    /// Success.
    pub const SUCCESS: u16 = 0x0000;
    /// Refused: out of resources (the file could not be written).
    pub const OUT_OF_RESOURCES: u16 = 0xA700;
    /// Error: data set does not match SOP class (missing or inconsistent UIDs).
    pub const DATASET_MISMATCH: u16 = 0xA900;
    /// Error: cannot understand (the data set does not parse).
    pub const CANNOT_UNDERSTAND: u16 = 0xC000;
    /// Refused: SOP class not supported.
    pub const SOP_CLASS_NOT_SUPPORTED: u16 = 0x0122;
}

/// Errors of the node and of the store client.
#[derive(Debug, thiserror::Error)]
pub enum NodeError {
    /// The configuration is unusable (AE title, folder).
    #[error("DICOM node configuration: {0}")]
    Config(String),
    /// A socket or file operation failed.
    #[error("{what}: {source}")]
    Io {
        /// What was being done.
        what: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The association could not be established or broke.
    #[error("DICOM association with {peer}: {detail}")]
    Association {
        /// The peer's address or AE title.
        peer: String,
        /// What went wrong.
        detail: String,
    },
    /// A file to send could not be read as DICOM.
    #[error("{path}: not a DICOM file the node can send: {detail}")]
    File {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        detail: String,
    },
    /// The peer answered a C-STORE with a failure status.
    #[error("C-STORE of {sop_instance} refused with status 0x{status:04X}")]
    Refused {
        /// The instance.
        sop_instance: String,
        /// The status the peer sent.
        status: u16,
    },
}

/// Checks an AE title: 1-16 characters of printable ASCII without backslash, not all
/// spaces (PS3.5 6.2).
pub fn check_ae_title(t: &str) -> Result<(), NodeError> {
    let ok = !t.trim().is_empty()
        && t.len() <= 16
        && t.bytes().all(|b| (0x20..0x7f).contains(&b) && b != b'\\');
    if ok {
        Ok(())
    } else {
        Err(NodeError::Config(format!(
            "AE title {t:?} must be 1-16 printable ASCII characters without a backslash"
        )))
    }
}

/// Whether `uid` is a valid DICOM UID (digits and dots, 1-64 characters, no empty
/// component, no leading zero in a component): the only UIDs the node uses as a file or
/// folder name, so that no name can leave the output folder.
pub fn valid_uid(uid: &str) -> bool {
    !uid.is_empty()
        && uid.len() <= 64
        && uid.split('.').all(|c| {
            !c.is_empty()
                && c.bytes().all(|b| b.is_ascii_digit())
                && (c == "0" || !c.starts_with('0'))
        })
}

/// A UID or string value as stored: without the trailing NUL or space padding.
pub(crate) fn trim_value(s: &str) -> &str {
    s.trim_end_matches(['\0', ' '])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uids_that_could_leave_the_folder_are_invalid() {
        assert!(valid_uid("1.2.840.10008.5.1.4.1.1.2"));
        assert!(valid_uid("2.25.0"));
        for bad in ["", "../etc", "1..2", "1.2.", "1.02", "1/2", &"1".repeat(65)] {
            assert!(!valid_uid(bad), "{bad:?}");
        }
    }

    #[test]
    fn ae_titles_are_checked() {
        assert!(check_ae_title("CTBOT").is_ok());
        assert!(check_ae_title("").is_err());
        assert!(check_ae_title("   ").is_err());
        assert!(check_ae_title("A\\B").is_err());
        assert!(check_ae_title("SEVENTEEN_CHARS_X").is_err());
    }
}
