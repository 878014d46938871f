//! Configurations and provenance: the presets' configurations, TOML files and tables
//! laid over them (unknown fields are errors), the provenance stub of every written
//! file, and the environment a dataset records.

use std::path::Path;

use anyhow::{Context, Result};
#[cfg(feature = "train")]
use o2o_attacks::o2op::O2opConfig;
use o2o_datasets::{Dataset, Provenance, Source, sha256_file};
use o2o_envs::EnvSpec;
#[cfg(feature = "train")]
use o2o_rl::train::Preset;

use crate::exit::UsageError;

/// The provenance stub every written file starts from; `command_line` is what the user
/// ran.
pub fn provenance(command_line: &[String]) -> Provenance {
    Provenance {
        tool: "o2o-audit".into(),
        tool_version: env!("CARGO_PKG_VERSION").into(),
        command: command_line.to_vec(),
        ..Default::default()
    }
}

/// `path` as the provenance source of what is made from it (an o2o-audit Parquet file).
pub fn parquet_source(path: &Path) -> Result<Source> {
    Ok(Source {
        path: path.display().to_string(),
        sha256: sha256_file(path)?,
        format: "o2o-parquet".into(),
    })
}

/// The canonical id of the environment `ds` records (its `o2o.env` as written when the
/// tool cannot parse it).
pub fn recorded_env(ds: &Dataset) -> String {
    let env = &ds.meta().env;
    EnvSpec::parse(env)
        .map(|s| s.canonical_id())
        .unwrap_or_else(|_| env.clone())
}

/// O2OP's configuration under `preset` (`poison --preset`, a bench surrogate's
/// `preset`): the `paper` preset is `O2opConfig::default()`, `quick` its `quick()`.
#[cfg(feature = "train")]
pub fn o2op_preset(preset: Preset) -> O2opConfig {
    match preset {
        Preset::Paper => O2opConfig::default(),
        Preset::Quick => O2opConfig::quick(),
    }
}

/// Merges `over` into `base`, table by table.
pub fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// `base` with `over` laid over it. The outer error is an internal one (`base` does not
/// serialise); the inner one is the user's (a field that is unknown or of the wrong type).
pub fn overlay_table<T>(base: &T, over: &toml::Table) -> Result<Result<T, toml::de::Error>>
where
    T: serde::Serialize + serde::de::DeserializeOwned,
{
    let mut table = toml::Table::try_from(base).context("serialising the preset")?;
    merge(&mut table, over.clone());
    Ok(toml::Value::Table(table).try_into())
}

/// The widest source excerpt a TOML error shows, in characters either side of the
/// error's column: the parser's own message quotes the whole line, which for a hostile
/// file is hundreds of kB (a fuzzed 200 kB line of `[`).
const TOML_EXCERPT: usize = 40;

/// A parse error of `text` as "line L, column C: message", with an excerpt of the line
/// clipped to [`TOML_EXCERPT`] characters either side of the column and a caret under it.
pub fn toml_error(text: &str, e: &toml::de::Error) -> String {
    let message = e.message().trim_end();
    let Some(start) = e.span().map(|s| s.start.min(text.len())) else {
        return message.to_string();
    };
    let start = (0..=start)
        .rev()
        .find(|&i| text.is_char_boundary(i))
        .unwrap_or(0);
    let line_start = text[..start].rfind('\n').map_or(0, |i| i + 1);
    let line_end = text[start..].find('\n').map_or(text.len(), |i| start + i);
    let line_no = text[..start].matches('\n').count() + 1;
    let before: Vec<char> = text[line_start..start].chars().collect();
    let column = before.len() + 1;
    let after: Vec<char> = text[start..line_end].chars().collect();
    let from = before.len().saturating_sub(TOML_EXCERPT);
    let to = after.len().min(TOML_EXCERPT);
    let head = if from > 0 { "…" } else { "" };
    let tail = if to < after.len() { "…" } else { "" };
    let shown: String = before[from..].iter().chain(&after[..to]).collect();
    let shown = shown.trim_end_matches('\r');
    let caret = " ".repeat(head.chars().count() + before.len() - from);
    format!("line {line_no}, column {column}: {message}\n  | {head}{shown}{tail}\n  | {caret}^")
}

/// `base` with the TOML file at `path` laid over it; unknown fields are errors naming the
/// file. Also returns the file's own table.
pub fn overlay<T>(base: &T, path: &Path) -> Result<(T, toml::Table)>
where
    T: serde::Serialize + serde::de::DeserializeOwned,
{
    let usage = |m: String| UsageError(format!("{}: {m}", path.display()));
    let text = std::fs::read_to_string(path).map_err(|e| usage(e.to_string()))?;
    let over: toml::Table = toml::from_str(&text)
        .map_err(|e| usage(format!("not valid TOML: {}", toml_error(&text, &e))))?;
    let merged = overlay_table(base, &over)?.map_err(|e| usage(e.to_string()))?;
    Ok((merged, over))
}

#[cfg(test)]
mod tests {
    use super::toml_error;

    fn err(text: &str) -> String {
        let e = toml::from_str::<toml::Table>(text).unwrap_err();
        toml_error(text, &e)
    }

    #[test]
    fn a_toml_error_names_line_and_column_and_clips_a_long_line() {
        let long = format!("seeds = {}", "[".repeat(200_000));
        let m = err(&long);
        assert!(m.starts_with("line 1, column "), "{m}");
        assert!(m.len() < 400, "{} bytes: {}", m.len(), &m[..400]);
        assert!(m.contains('…'), "{m}");
        let m = err("a = 1\nb = = 2\n");
        assert!(m.starts_with("line 2, column 5: "), "{m}");
        assert!(m.contains("\n  | b = = 2\n  |     ^"), "{m}");
        // A multibyte line is cut on characters, not bytes.
        let m = err(&format!("k = \"{}\n", "é".repeat(100)));
        assert!(m.starts_with("line 1, column "), "{m}");
    }
}
