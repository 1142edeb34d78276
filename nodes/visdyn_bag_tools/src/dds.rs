//! Raw CDR samples on DDS: the recorder stores what arrived and the player
//! sends what was stored, byte for byte, without decoding into a type.
//!
//! RustDDS hands a reader the body and the representation identifier
//! separately; [`RawAdapter`] puts the 4-byte encapsulation header back
//! (`00 01 00 00` little endian, `00 00 00 00` big endian; the two option
//! bytes, which RustDDS does not pass on, are written as zero, as ROS 2
//! writers send them for these `@final` types). The player strips the header
//! and sends the body with the same representation.

use bytes::Bytes;
use rustdds::no_key::{Decode, DefaultDecoder, DeserializerAdapter, SerializerAdapter};
use rustdds::RepresentationIdentifier;

/// A sample as CDR bytes with the encapsulation header.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RawSample(pub Vec<u8>);

/// The (de)serializer adapter for [`RawSample`].
pub struct RawAdapter;

/// Why a raw sample could not be handled.
#[derive(Debug, thiserror::Error)]
pub enum RawError {
    /// Not plain CDR.
    #[error("unsupported representation {0:02x?} (only plain CDR is recorded)")]
    Representation([u8; 2]),
    /// Shorter than the encapsulation header.
    #[error("sample of {0} bytes has no encapsulation header")]
    Short(usize),
}

const ENCODINGS: [RepresentationIdentifier; 2] = [
    RepresentationIdentifier::CDR_LE,
    RepresentationIdentifier::CDR_BE,
];

impl DeserializerAdapter<RawSample> for RawAdapter {
    type Error = RawError;
    type Decoded = RawSample;

    fn supported_encodings() -> &'static [RepresentationIdentifier] {
        &ENCODINGS
    }

    fn transform_decoded(decoded: Self::Decoded) -> RawSample {
        decoded
    }
}

/// The decoder of [`RawAdapter`].
#[derive(Clone, Copy)]
pub struct RawDecoder;

impl<'de> Decode<'de, RawSample> for RawDecoder {
    type Error = RawError;

    fn decode_bytes(
        self,
        input_bytes: &'de [u8],
        encoding: RepresentationIdentifier,
    ) -> Result<RawSample, RawError> {
        let header = if encoding == RepresentationIdentifier::CDR_LE {
            visdyn_msgs::cdr::CDR_LE
        } else if encoding == RepresentationIdentifier::CDR_BE {
            visdyn_msgs::cdr::CDR_BE
        } else {
            return Err(RawError::Representation([0xff, 0xff]));
        };
        let mut v = Vec::with_capacity(input_bytes.len() + 4);
        v.extend_from_slice(&header);
        v.extend_from_slice(input_bytes);
        Ok(RawSample(v))
    }
}

impl DefaultDecoder<RawSample> for RawAdapter {
    type Decoder = RawDecoder;
    const DECODER: RawDecoder = RawDecoder;
}

impl SerializerAdapter<RawSample> for RawAdapter {
    type Error = RawError;

    fn output_encoding() -> RepresentationIdentifier {
        RepresentationIdentifier::CDR_LE
    }

    fn to_bytes(value: &RawSample) -> Result<Bytes, RawError> {
        let v = &value.0;
        if v.len() < 4 {
            return Err(RawError::Short(v.len()));
        }
        if v[..2] != visdyn_msgs::cdr::CDR_LE[..2] {
            return Err(RawError::Representation([v[0], v[1]]));
        }
        Ok(Bytes::copy_from_slice(&v[4..]))
    }
}

/// The DDS topic of ROS topic `name` (after remaps) with ROS type
/// `type_name` (`pkg/msg/Type`), by the ROS 2 naming rules (`rt/...`,
/// `pkg::msg::dds_::Type_`): the recorder's readers and the player's writers.
pub fn raw_topic(
    participant: &rustdds::DomainParticipant,
    name: &str,
    type_name: &str,
    qos: &rustdds::QosPolicies,
) -> anyhow::Result<rustdds::Topic> {
    use anyhow::Context as _;
    let (pkg, ty) = type_name
        .split_once("/msg/")
        .with_context(|| format!("type name {type_name:?} without /msg/"))?;
    participant
        .create_topic(
            format!("rt{name}"),
            format!("{pkg}::msg::dds_::{ty}_"),
            qos,
            rustdds::TopicKind::NoKey,
        )
        .with_context(|| format!("topic {name}"))
}

/// The topics a node's `topics` parameter names (comma-separated; empty:
/// every topic of the table, `visdyn_msgs::topics::ALL`); a name that is not
/// one of the system's topics is refused, naming the known ones.
pub fn topic_specs(list: &str) -> anyhow::Result<Vec<&'static visdyn_msgs::topic::TopicSpec>> {
    use visdyn_msgs::topics::ALL;
    if list.trim().is_empty() {
        return Ok(ALL.iter().collect());
    }
    list.split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|name| {
            ALL.iter().find(|t| t.name == name).ok_or_else(|| {
                anyhow::anyhow!(
                    "parameter topics: {name:?} is not a topic of the system (known: {})",
                    ALL.iter().map(|t| t.name).collect::<Vec<_>>().join(", ")
                )
            })
        })
        .collect()
}

/// A raw reader for each of `specs`, on the DDS topic of `names[k]` (the
/// spec's name after remaps), with the topic table's QoS.
pub fn raw_readers(
    participant: &rustdds::DomainParticipant,
    subscriber: &rustdds::Subscriber,
    specs: &[&visdyn_msgs::topic::TopicSpec],
    names: &[String],
) -> anyhow::Result<Vec<rustdds::no_key::SimpleDataReader<RawSample, RawAdapter>>> {
    use anyhow::Context as _;
    specs
        .iter()
        .zip(names)
        .map(|(spec, name)| {
            let qos: rustdds::QosPolicies = (&visdyn_ros::qos::qos_profile(spec.qos)).into();
            let topic = raw_topic(participant, name, spec.type_name, &qos)?;
            subscriber
                .create_simple_datareader_no_key::<RawSample, RawAdapter>(&topic, Some(qos))
                .with_context(|| format!("reader {name}"))
        })
        .collect()
}
