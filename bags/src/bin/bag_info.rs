//! `bag_info <bag>`: reads a bag (directory or `.mcap`) to its end with the
//! streaming reader and prints one JSON line: messages per topic, messages
//! that do not decode as their type, how each file ended, and whether the
//! bag is complete. Exit status 1 with `error: ...` on a corrupt bag;
//! `--help` and `--version` print and exit 0, a missing or extra argument is
//! a usage error (exit status 2).

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context as _, Result};
use clap::Parser;
use visdyn_bags::{BagReader, FileEnd};

/// Read a bag to its end and print one JSON line: messages per topic,
/// undecodable messages, how each file ended, whether the bag is complete.
#[derive(Parser, Debug)]
#[command(name = "bag_info", version)]
struct Args {
    /// Bag directory or .mcap file.
    bag: PathBuf,
}

fn main() -> Result<()> {
    let args = Args::parse();
    let path = args.bag.display().to_string();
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

#[cfg(test)]
mod tests {
    use super::Args;
    use clap::error::ErrorKind;
    use clap::{CommandFactory as _, Parser as _};

    #[test]
    fn the_cli_is_well_formed() {
        Args::command().debug_assert();
    }

    #[test]
    fn help_and_version_are_flags_not_paths() {
        let help = Args::try_parse_from(["bag_info", "--help"]).unwrap_err();
        assert_eq!(help.kind(), ErrorKind::DisplayHelp);
        let text = help.to_string();
        assert!(text.contains("Usage: bag_info <BAG>"), "{text}");
        assert!(text.contains("Bag directory or .mcap file"), "{text}");
        let version = Args::try_parse_from(["bag_info", "--version"]).unwrap_err();
        assert_eq!(version.kind(), ErrorKind::DisplayVersion);
        assert!(
            version.to_string().contains(env!("CARGO_PKG_VERSION")),
            "{version}"
        );
    }

    #[test]
    fn a_path_is_taken_and_a_missing_one_is_a_usage_error() {
        let a = Args::try_parse_from(["bag_info", "bags/fake_seed3"]).unwrap();
        assert_eq!(a.bag, std::path::PathBuf::from("bags/fake_seed3"));
        let missing = Args::try_parse_from(["bag_info"]).unwrap_err();
        assert_eq!(missing.kind(), ErrorKind::MissingRequiredArgument);
        let extra = Args::try_parse_from(["bag_info", "a", "b"]).unwrap_err();
        assert_eq!(extra.kind(), ErrorKind::UnknownArgument);
    }
}
