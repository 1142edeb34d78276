//! `bag_info <bag>`: reads a bag (directory or `.mcap`) to its end with the
//! streaming reader and prints one JSON line: messages per topic, messages
//! that do not decode as their type, how each file ended, and whether the
//! bag is complete. Exit status 1 with `error: ...` on a corrupt bag.

use std::collections::BTreeMap;

use anyhow::{Context as _, Result};
use visdyn_bags::{BagReader, FileEnd};

fn main() -> Result<()> {
    let path = std::env::args()
        .nth(1)
        .context("usage: bag_info <bag directory or .mcap>")?;
    let mut reader = BagReader::open(&path).with_context(|| format!("opening {path}"))?;
    let mut per_topic: BTreeMap<String, u64> = BTreeMap::new();
    let mut undecodable = 0u64;
    let mut unknown_type = 0u64;
    let mut messages = 0u64;
    let mut last_log_time = 0u64;
    let mut out_of_order = 0u64;
    let mut error = None;
    for m in reader.by_ref() {
        match m {
            Ok(m) => {
                messages += 1;
                *per_topic.entry(m.topic().to_string()).or_default() += 1;
                match m.check_known() {
                    Some(Ok(())) => {}
                    Some(Err(_)) => undecodable += 1,
                    None => unknown_type += 1,
                }
                if m.log_time_nanos < last_log_time {
                    out_of_order += 1;
                }
                last_log_time = last_log_time.max(m.log_time_nanos);
            }
            Err(e) => {
                error = Some(e);
                break;
            }
        }
    }
    let files: Vec<_> = reader
        .file_ends()
        .into_iter()
        .map(|(p, end)| {
            let end = match end {
                Some(FileEnd::Complete) => serde_json::json!("complete"),
                Some(FileEnd::Truncated { offset, detail }) => {
                    serde_json::json!({"truncated_at": offset, "detail": detail})
                }
                None => serde_json::json!(null),
            };
            serde_json::json!({"path": p, "end": end})
        })
        .collect();
    println!(
        "{}",
        serde_json::json!({
            "messages": messages,
            "topics": per_topic,
            "undecodable": undecodable,
            "unknown_type": unknown_type,
            "out_of_order": out_of_order,
            "files": files,
            "complete": error.is_none() && reader.complete(),
        })
    );
    match error {
        Some(e) => Err(anyhow::Error::new(e).context(format!("reading {path}"))),
        None => Ok(()),
    }
}
