//! The storage service class user: what a scanner does to send a series.

use crate::{EXPLICIT_VR_LE, IMPLICIT_VR_LE, NodeError, VERIFICATION, trim_value};
use dicom_core::{DataElement, VR, dicom_value};
use dicom_dictionary_std::tags;
use dicom_encoding::TransferSyntaxIndex;
use dicom_object::{InMemDicomObject, open_file};
use dicom_transfer_syntax_registry::TransferSyntaxRegistry;
use dicom_ul::ClientAssociationOptions;
use dicom_ul::Pdu;
use dicom_ul::association::ClientAssociation;
use dicom_ul::pdu::{PDataValue, PDataValueType, PresentationContextResultReason};
use std::io::Write as _;
use std::net::TcpStream;
use std::path::PathBuf;
use std::time::Duration;

/// What a store sent.
#[derive(Clone, Debug, PartialEq)]
pub struct StoreReport {
    /// Instances stored.
    pub instances: usize,
    /// Bytes of data sets sent.
    pub bytes: usize,
}

fn assoc_err(peer: &str) -> impl Fn(dicom_ul::association::Error) -> NodeError + '_ {
    move |e| NodeError::Association {
        peer: peer.to_string(),
        detail: e.to_string(),
    }
}

fn options<'a>(calling: &'a str, called: &'a str) -> ClientAssociationOptions<'a> {
    ClientAssociationOptions::new()
        .calling_ae_title(calling)
        .called_ae_title(called)
        .max_pdu_length(65_536)
        .read_timeout(Duration::from_secs(30))
        .write_timeout(Duration::from_secs(30))
        .connection_timeout(Duration::from_secs(5))
}

/// C-ECHO: checks that the node at `addr` (host:port) answers as `called`.
pub fn echo(addr: &str, calling: &str, called: &str) -> Result<(), NodeError> {
    let mut a = options(calling, called)
        .with_presentation_context(VERIFICATION, vec![IMPLICIT_VR_LE])
        .establish(addr)
        .map_err(assoc_err(addr))?;
    let pc = accepted(&a, VERIFICATION).ok_or_else(|| NodeError::Association {
        peer: addr.into(),
        detail: "Verification was not accepted".into(),
    })?;
    let cmd = InMemDicomObject::command_from_element_iter([
        DataElement::new(
            tags::AFFECTED_SOP_CLASS_UID,
            VR::UI,
            dicom_value!(Str, VERIFICATION),
        ),
        DataElement::new(tags::COMMAND_FIELD, VR::US, dicom_value!(U16, [0x0030])),
        DataElement::new(tags::MESSAGE_ID, VR::US, dicom_value!(U16, [1])),
        DataElement::new(
            tags::COMMAND_DATA_SET_TYPE,
            VR::US,
            dicom_value!(U16, [0x0101]),
        ),
    ]);
    send_command(&mut a, pc.0, &cmd, addr)?;
    let code = response_status(&mut a, addr)?;
    let _ = a.release();
    if code == 0 {
        Ok(())
    } else {
        Err(NodeError::Refused {
            sop_instance: "C-ECHO".into(),
            status: code,
        })
    }
}

/// The accepted context for `class`: (id, transfer syntax).
fn accepted(a: &ClientAssociation<TcpStream>, class: &str) -> Option<(u8, String)> {
    a.presentation_contexts()
        .iter()
        .find(|c| {
            c.reason == PresentationContextResultReason::Acceptance
                && trim_value(&c.abstract_syntax) == class
        })
        .map(|c| (c.id, trim_value(&c.transfer_syntax).to_string()))
}

fn send_command(
    a: &mut ClientAssociation<TcpStream>,
    pc: u8,
    cmd: &InMemDicomObject,
    peer: &str,
) -> Result<(), NodeError> {
    let ts = dicom_transfer_syntax_registry::entries::IMPLICIT_VR_LITTLE_ENDIAN.erased();
    let mut data = Vec::with_capacity(160);
    cmd.write_dataset_with_ts(&mut data, &ts)
        .map_err(|e| NodeError::Association {
            peer: peer.into(),
            detail: format!("encoding a command: {e}"),
        })?;
    a.send(&Pdu::PData {
        data: vec![PDataValue {
            presentation_context_id: pc,
            value_type: PDataValueType::Command,
            is_last: true,
            data,
        }],
    })
    .map_err(assoc_err(peer))
}

fn response_status(a: &mut ClientAssociation<TcpStream>, peer: &str) -> Result<u16, NodeError> {
    let bad = |d: String| NodeError::Association {
        peer: peer.into(),
        detail: d,
    };
    let mut bytes = Vec::new();
    loop {
        match a.receive().map_err(assoc_err(peer))? {
            Pdu::PData { data } => {
                let mut last = false;
                for v in data {
                    if v.value_type == PDataValueType::Command {
                        bytes.extend_from_slice(&v.data);
                        last |= v.is_last;
                    }
                }
                if last {
                    break;
                }
            }
            other => return Err(bad(format!("unexpected {}", other.short_description()))),
        }
    }
    let ts = dicom_transfer_syntax_registry::entries::IMPLICIT_VR_LITTLE_ENDIAN.erased();
    let cmd = InMemDicomObject::read_dataset_with_ts(&bytes[..], &ts)
        .map_err(|e| bad(format!("unreadable response: {e}")))?;
    cmd.element(tags::STATUS)
        .ok()
        .and_then(|e| e.to_int::<u16>().ok())
        .ok_or_else(|| bad("response without a status".into()))
}

/// C-STORE of `files` (DICOM files of CT or Enhanced CT images) to the node at `addr`
/// (host:port) called `called`, in one association; stops at the first refusal.
pub fn store_files(
    addr: &str,
    calling: &str,
    called: &str,
    files: &[PathBuf],
) -> Result<StoreReport, NodeError> {
    let mut objs = Vec::with_capacity(files.len());
    for f in files {
        let file_err = |detail: String| NodeError::File {
            path: f.clone(),
            detail,
        };
        let obj = open_file(f).map_err(|e| file_err(e.to_string()))?;
        let class = trim_value(obj.meta().media_storage_sop_class_uid()).to_string();
        let instance = trim_value(obj.meta().media_storage_sop_instance_uid()).to_string();
        objs.push((obj, class, instance));
    }
    let mut classes: Vec<&str> = objs.iter().map(|o| o.1.as_str()).collect();
    classes.sort_unstable();
    classes.dedup();
    let mut opts = options(calling, called);
    for c in &classes {
        opts = opts.with_presentation_context(*c, vec![EXPLICIT_VR_LE, IMPLICIT_VR_LE]);
    }
    let mut a = opts.establish(addr).map_err(assoc_err(addr))?;
    let mut report = StoreReport {
        instances: 0,
        bytes: 0,
    };
    for (id, (obj, class, instance)) in objs.iter().enumerate() {
        let (pc, ts_uid) = accepted(&a, class).ok_or_else(|| NodeError::Association {
            peer: addr.into(),
            detail: format!("SOP class {class} was not accepted"),
        })?;
        let ts = TransferSyntaxRegistry
            .get(&ts_uid)
            .ok_or_else(|| NodeError::Association {
                peer: addr.into(),
                detail: format!("transfer syntax {ts_uid}"),
            })?;
        let mut data = Vec::with_capacity(1 << 20);
        obj.write_dataset_with_ts(&mut data, ts)
            .map_err(|e| NodeError::File {
                path: files[id].clone(),
                detail: e.to_string(),
            })?;
        let message_id = (id % 65_535 + 1) as u16;
        let cmd = InMemDicomObject::command_from_element_iter([
            DataElement::new(
                tags::AFFECTED_SOP_CLASS_UID,
                VR::UI,
                dicom_value!(Str, class.as_str()),
            ),
            DataElement::new(tags::COMMAND_FIELD, VR::US, dicom_value!(U16, [0x0001])),
            DataElement::new(tags::MESSAGE_ID, VR::US, dicom_value!(U16, [message_id])),
            DataElement::new(tags::PRIORITY, VR::US, dicom_value!(U16, [0x0000])),
            DataElement::new(
                tags::COMMAND_DATA_SET_TYPE,
                VR::US,
                dicom_value!(U16, [0x0000]),
            ),
            DataElement::new(
                tags::AFFECTED_SOP_INSTANCE_UID,
                VR::UI,
                dicom_value!(Str, instance.as_str()),
            ),
        ]);
        send_command(&mut a, pc, &cmd, addr)?;
        {
            let mut w = a.send_pdata(pc);
            w.write_all(&data).map_err(|source| NodeError::Io {
                what: format!("sending {}", files[id].display()),
                source,
            })?;
            w.finish().map_err(|source| NodeError::Io {
                what: format!("sending {}", files[id].display()),
                source,
            })?;
        }
        let code = response_status(&mut a, addr)?;
        // Success, or a warning (0xB000, 0xB007, 0xB006): stored.
        if code != 0 && (code & 0xF000) != 0xB000 {
            let _ = a.abort();
            return Err(NodeError::Refused {
                sop_instance: instance.clone(),
                status: code,
            });
        }
        report.instances += 1;
        report.bytes += data.len();
    }
    a.release().map_err(assoc_err(addr))?;
    Ok(report)
}
