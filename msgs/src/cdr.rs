//! CDR (XCDR1) encoding of messages, as ROS 2 puts them on the wire and in
//! bags: a 4-byte encapsulation header (`00 01` little endian or `00 00` big
//! endian, then two option bytes), then the plain-CDR body.
//!
//! [`decode`] is the entry point for bytes from outside (the network, a bag):
//! it checks the header, decodes without panicking on any input, rejects
//! trailing garbage and validates the result ([`RosMessage::validate`]).

use byteorder::{BigEndian, LittleEndian};

use crate::{RosMessage, ValidationError};

/// Length of the encapsulation header that precedes every CDR body.
pub const ENCAPSULATION_LEN: usize = 4;
/// Encapsulation header of plain CDR, little endian, the ROS 2 default.
pub const CDR_LE: [u8; 4] = [0x00, 0x01, 0x00, 0x00];
/// Encapsulation header of plain CDR, big endian.
pub const CDR_BE: [u8; 4] = [0x00, 0x00, 0x00, 0x00];

/// The largest tail of zero padding accepted after a message body: a writer
/// may pad the sample to a multiple of 4 (or 8) bytes.
const MAX_TRAILING_PADDING: usize = 7;

/// Why bytes did not decode into a message.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// Fewer bytes than the 4-byte encapsulation header.
    #[error("{type_name}: buffer of {len} bytes is shorter than the 4-byte encapsulation header")]
    MissingHeader {
        /// The type that was expected.
        type_name: &'static str,
        /// Length of the buffer.
        len: usize,
    },
    /// The encapsulation header names a representation other than plain CDR
    /// (XCDR2 from an `@appendable` type, parameter lists, ...).
    #[error(
        "{type_name}: unsupported encapsulation {found:02x?}; expected plain CDR (00 01 little endian or 00 00 big endian): {hint}"
    )]
    UnsupportedEncapsulation {
        /// The type that was expected.
        type_name: &'static str,
        /// The first two header bytes.
        found: [u8; 2],
        /// What that representation is, for people.
        hint: &'static str,
    },
    /// The body ended before the message did.
    #[error("{type_name}: truncated: the body ended after {len} bytes, inside the message")]
    Truncated {
        /// The type that was expected.
        type_name: &'static str,
        /// Body length (without the header).
        len: usize,
    },
    /// The body is not a valid encoding of the type (bad UTF-8, a bool that
    /// is neither 0 nor 1, ...).
    #[error("{type_name}: malformed CDR: {reason}")]
    Malformed {
        /// The type that was expected.
        type_name: &'static str,
        /// What the decoder found, for people.
        reason: String,
    },
    /// Bytes left over after the message: usually a different type was sent
    /// on the topic.
    #[error(
        "{type_name}: {extra} bytes left after the message ({consumed} of {len} body bytes used): wrong type on this topic?"
    )]
    TrailingBytes {
        /// The type that was expected.
        type_name: &'static str,
        /// Body bytes the message used.
        consumed: usize,
        /// Body length.
        len: usize,
        /// Bytes left over.
        extra: usize,
    },
    /// Decoded, but the content is invalid (an image's data length disagrees
    /// with height x step, say).
    #[error(transparent)]
    Invalid(#[from] ValidationError),
}

/// Why a message did not encode.
#[derive(Debug, thiserror::Error)]
#[error("{type_name}: cannot encode: {reason}")]
pub struct EncodeError {
    /// The type being encoded.
    pub type_name: &'static str,
    /// What went wrong, for people.
    pub reason: String,
}

/// Encodes a message as little-endian plain CDR with its encapsulation header,
/// the bytes ROS 2 sends on the wire and stores in bags. The message is
/// validated first, so nothing invalid leaves the process.
pub fn encode<M: RosMessage>(msg: &M) -> Result<Vec<u8>, EncodeError> {
    msg.validate().map_err(|e| EncodeError {
        type_name: M::TYPE_NAME,
        reason: e.to_string(),
    })?;
    encode_unchecked(msg)
}

/// Encodes without validating: for tests that need invalid messages on the
/// wire, and for callers that validated already.
pub fn encode_unchecked<M: RosMessage>(msg: &M) -> Result<Vec<u8>, EncodeError> {
    let mut out = Vec::with_capacity(64);
    out.extend_from_slice(&CDR_LE);
    cdr_encoding::to_writer::<M, LittleEndian, _>(&mut out, msg).map_err(|e| EncodeError {
        type_name: M::TYPE_NAME,
        reason: e.to_string(),
    })?;
    Ok(out)
}

/// Decodes and validates a message from CDR bytes with their encapsulation
/// header. Never panics; every failure is a [`DecodeError`].
pub fn decode<M: RosMessage>(bytes: &[u8]) -> Result<M, DecodeError> {
    let msg = decode_unvalidated::<M>(bytes)?;
    msg.validate()?;
    Ok(msg)
}

/// Decodes without the semantic validation of [`decode`] (structure,
/// header and trailing bytes are still checked).
pub fn decode_unvalidated<M: RosMessage>(bytes: &[u8]) -> Result<M, DecodeError> {
    let type_name = M::TYPE_NAME;
    if bytes.len() < ENCAPSULATION_LEN {
        return Err(DecodeError::MissingHeader {
            type_name,
            len: bytes.len(),
        });
    }
    let (header, body) = bytes.split_at(ENCAPSULATION_LEN);
    let result = match [header[0], header[1]] {
        [0x00, 0x01] => cdr_encoding::from_bytes::<M, LittleEndian>(body),
        [0x00, 0x00] => cdr_encoding::from_bytes::<M, BigEndian>(body),
        found => {
            return Err(DecodeError::UnsupportedEncapsulation {
                type_name,
                found,
                hint: encapsulation_hint(found),
            })
        }
    };
    let (msg, consumed) = result.map_err(|e| match e {
        cdr_encoding::Error::Eof => DecodeError::Truncated {
            type_name,
            len: body.len(),
        },
        other => DecodeError::Malformed {
            type_name,
            reason: other.to_string(),
        },
    })?;
    let extra = body.len().saturating_sub(consumed);
    if extra > MAX_TRAILING_PADDING || body[consumed..].iter().any(|&b| b != 0) {
        return Err(DecodeError::TrailingBytes {
            type_name,
            consumed,
            len: body.len(),
            extra,
        });
    }
    Ok(msg)
}

fn encapsulation_hint(found: [u8; 2]) -> &'static str {
    match found {
        [0x00, 0x02] | [0x00, 0x03] => "PL_CDR (parameter list), used for mutable types",
        [0x00, 0x06] | [0x00, 0x07] => {
            "XCDR2 plain: the sender's type is @appendable or XCDR2; declare it @final"
        }
        [0x00, 0x08] | [0x00, 0x09] => {
            "XCDR2 delimited: the sender's type is @appendable; declare it @final"
        }
        [0x00, 0x0a] | [0x00, 0x0b] => "XCDR2 parameter list, used for @mutable types",
        _ => "not a known encapsulation: not CDR at all?",
    }
}
