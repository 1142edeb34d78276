//! Cross-implementation CDR: every golden file that Cyclone DDS serialized
//! (`msgs/tests/golden/generate.py`) decodes here to the value it was made
//! from, and that value encodes here to the very same bytes.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use base64::Engine as _;
use serde_json::Value;
use visdyn_msgs::{cdr, dispatch_message_type, RosMessage, ALL_TYPES};

fn golden_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden")
}

/// Replaces `{"$base64": "..."}` (how the generator writes bytes) with the
/// array of numbers serde expects for `Vec<u8>` and `[u8; N]`.
fn unwrap_bytes(v: Value) -> Value {
    match v {
        Value::Object(map) if map.len() == 1 && map.contains_key("$base64") => {
            let text = map["$base64"].as_str().expect("$base64 holds a string");
            let bytes = base64::engine::general_purpose::STANDARD
                .decode(text)
                .expect("valid base64");
            Value::Array(bytes.into_iter().map(Value::from).collect())
        }
        Value::Object(map) => {
            Value::Object(map.into_iter().map(|(k, v)| (k, unwrap_bytes(v))).collect())
        }
        Value::Array(items) => Value::Array(items.into_iter().map(unwrap_bytes).collect()),
        other => other,
    }
}

fn check_case<M: RosMessage>(value: &Value, wire: &[u8], case: &str) {
    let expected: M = serde_json::from_value(unwrap_bytes(value.clone()))
        .unwrap_or_else(|e| panic!("{case}: the JSON value does not fit {}: {e}", M::TYPE_NAME));
    // Defaults are not always valid content (an Image with no encoding):
    // the wire format is checked for every case, validation for the others.
    let decoded: M = cdr::decode_unvalidated(wire).unwrap_or_else(|e| panic!("{case}: {e}"));
    assert_eq!(
        decoded, expected,
        "{case}: Cyclone's bytes decode to another value"
    );
    if !case.ends_with("__default") {
        decoded.validate().unwrap_or_else(|e| panic!("{case}: {e}"));
    }
    let encoded = cdr::encode_unchecked(&expected).unwrap_or_else(|e| panic!("{case}: {e}"));
    assert_eq!(
        encoded, wire,
        "{case}: Rust encodes other bytes than Cyclone DDS"
    );
}

#[test]
fn every_golden_file_decodes_to_its_value_and_encodes_to_the_same_bytes() {
    let mut covered = BTreeSet::new();
    let mut cases = 0;
    for entry in std::fs::read_dir(golden_dir()).expect("golden dir") {
        let path = entry.expect("dir entry").path();
        if path.extension().and_then(|e| e.to_str()) != Some("json") {
            continue;
        }
        let doc: Value = serde_json::from_str(&std::fs::read_to_string(&path).expect("read json"))
            .expect("json");
        let type_name = doc["type"].as_str().expect("type").to_string();
        let wire = std::fs::read(path.with_extension("cdr")).expect("the .cdr beside the .json");
        let case = path.file_stem().unwrap().to_string_lossy().to_string();
        dispatch_message_type!(type_name.as_str(), check_case, &doc["value"], &wire, &case)
            .unwrap_or_else(|| panic!("{case}: unknown type {type_name}"));
        covered.insert(type_name);
        cases += 1;
    }
    let all: BTreeSet<String> = ALL_TYPES.iter().map(|s| s.to_string()).collect();
    assert_eq!(covered, all, "every message type has golden cases");
    assert!(cases >= 3 * ALL_TYPES.len(), "only {cases} cases");
}

#[test]
fn the_224_rgb8_image_round_trips_with_its_pixels() {
    let wire = std::fs::read(golden_dir().join("sensor_msgs__Image__rgb8_224.cdr")).unwrap();
    let img: visdyn_msgs::sensor_msgs::Image = cdr::decode(&wire).unwrap();
    assert_eq!((img.height, img.width, img.step), (224, 224, 672));
    assert_eq!(img.encoding, "rgb8");
    assert_eq!(img.data.len(), 224 * 224 * 3);
    assert_eq!(cdr::encode(&img).unwrap(), wire);
}
