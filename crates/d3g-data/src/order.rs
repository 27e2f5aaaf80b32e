//! Order matrices: `<v>_order.csv` (sim `%.18e` floats or real two-digit antisymmetric
//! integers) and `<v>_order.json` (`parents` lists), read into our graph convention.
//!
//! `order[i][j] == -1` means object j+1 lies on object i+1, so `graph = (order == -1)` with no
//! transpose: `graph[i][j] = 1` means i is blocked by j. Only −1 cells are edges; the +1 cells
//! of real files are the mirrored side and are checked, then ignored.
//!
//! A CSV is in the real format when every cell is written as a two-character integer (`00`,
//! `01`, `-1`) or when any cell is +1. Such a matrix is antisymmetric, and both sides are
//! checked: a −1 at (i, j) needs a +1 at (j, i), and a +1 at (i, j) a −1 at (j, i). Sim CSVs
//! (`%.18e` floats, only 0 and −1) are one-sided.

use std::path::{Path, PathBuf};

use crate::error::{DataError, Result};
use crate::graph::Graph;
use crate::limits::MAX_OBJECTS;

/// Refuses an order file of `n` objects beyond [`MAX_OBJECTS`] (its graph would be `n × n`).
fn check_objects(path: &Path, n: usize) -> Result<()> {
    if n > MAX_OBJECTS {
        return Err(DataError::TooLarge {
            path: path.to_path_buf(),
            problem: format!(
                "the order matrix has {n} objects, more than the limit of {MAX_OBJECTS} objects \
                 per view (MAX_OBJECTS)"
            ),
        });
    }
    Ok(())
}

/// Parses the text of an order CSV (sim or real format) into a graph.
///
/// Empty text is a 0×0 matrix and a single value a 1×1 matrix, as `np.atleast_2d` gives.
pub fn parse_csv(text: &str, path: &Path) -> Result<Graph> {
    let csv_err = |line: usize, problem: String| DataError::Csv {
        path: path.to_path_buf(),
        line,
        problem,
    };
    let mut order: Vec<Vec<i8>> = Vec::new();
    // Every cell written as MGN-Real writes them (`00`, `01`, `-1`).
    let mut two_char_integers = true;
    for (index, line) in text.lines().enumerate() {
        let line_no = index + 1;
        if line.trim().is_empty() {
            if text.lines().skip(index).all(|l| l.trim().is_empty()) {
                break;
            }
            return Err(csv_err(line_no, "empty line inside the matrix".into()));
        }
        check_objects(path, line_no)?;
        let mut row = Vec::new();
        for (col, field) in line.split(',').enumerate() {
            check_objects(path, col + 1)?;
            let field = field.trim();
            two_char_integers &= matches!(field, "00" | "01" | "-1");
            let value: f64 = field.parse().map_err(|_| {
                csv_err(
                    line_no,
                    format!("column {}: `{field}` is not a number", col + 1),
                )
            })?;
            let cell = match value {
                -1.0 => -1,
                0.0 => 0,
                1.0 => 1,
                _ => {
                    return Err(csv_err(
                        line_no,
                        format!("column {}: value {field} is not -1, 0 or 1", col + 1),
                    ))
                }
            };
            row.push(cell);
        }
        if let Some(first) = order.first() {
            if row.len() != first.len() {
                return Err(csv_err(
                    line_no,
                    format!(
                        "ragged row: {} values, line 1 has {}",
                        row.len(),
                        first.len()
                    ),
                ));
            }
        }
        order.push(row);
    }
    let n = order.len();
    if let Some(first) = order.first() {
        if first.len() != n {
            return Err(csv_err(
                n,
                format!("matrix is not square: {n} rows of {} columns", first.len()),
            ));
        }
    }
    let antisymmetric = two_char_integers || order.iter().flatten().any(|&c| c == 1);
    for (i, row) in order.iter().enumerate() {
        for (j, &cell) in row.iter().enumerate() {
            if antisymmetric && cell == -1 && order[j][i] != 1 {
                return Err(csv_err(
                    i + 1,
                    format!(
                        "cell ({}, {}) is -1 but its mirror ({}, {}) is not +1 \
                         (a real-format order matrix is antisymmetric)",
                        i + 1,
                        j + 1,
                        j + 1,
                        i + 1
                    ),
                ));
            }
            if cell == 1 && order[j][i] != -1 {
                return Err(csv_err(
                    i + 1,
                    format!(
                        "cell ({}, {}) is +1 but its mirror ({}, {}) is not -1",
                        i + 1,
                        j + 1,
                        j + 1,
                        i + 1
                    ),
                ));
            }
        }
    }
    Ok(order
        .iter()
        .map(|row| row.iter().map(|&c| u8::from(c == -1)).collect())
        .collect())
}

/// Parses the text of a sim `<v>_order.json` (edges from the `parents` lists; id 0 is the
/// "no parent" sentinel and is skipped).
pub fn parse_json(text: &str, path: &Path) -> Result<Graph> {
    let json_err = |problem: String| DataError::Json {
        path: path.to_path_buf(),
        problem,
    };
    let value: serde_json::Value =
        serde_json::from_str(text).map_err(|e| json_err(format!("invalid JSON: {e}")))?;
    let objects = value
        .as_object()
        .ok_or_else(|| json_err("top level is not an object".into()))?;
    let n = objects.len();
    check_objects(path, n)?;
    let mut graph = vec![vec![0u8; n]; n];
    for (key, entry) in objects {
        let id: usize = key
            .parse()
            .ok()
            .filter(|id| (1..=n).contains(id))
            .ok_or_else(|| json_err(format!("key `{key}` is not an object id in 1..={n}")))?;
        let parents = entry
            .get("parents")
            .and_then(|p| p.as_array())
            .ok_or_else(|| json_err(format!("object {id} has no `parents` list")))?;
        for parent in parents {
            let pid = parent
                .get("id")
                .and_then(|p| p.as_u64())
                .ok_or_else(|| json_err(format!("object {id}: a parent has no integer `id`")))?
                as usize;
            if pid == 0 {
                continue;
            }
            if pid > n {
                return Err(json_err(format!(
                    "object {id}: parent {pid} is not an object id in 1..={n}"
                )));
            }
            graph[id - 1][pid - 1] = 1;
        }
    }
    Ok(graph)
}

/// Reads an order file, choosing the parser by extension (`.json`, otherwise CSV).
pub fn read(path: &Path) -> Result<Graph> {
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    // A UTF-8 byte-order mark (as some Windows tools write) is not part of the data.
    let text = text.strip_prefix('\u{feff}').unwrap_or(&text);
    if path.extension().is_some_and(|e| e == "json") {
        parse_json(text, path)
    } else {
        parse_csv(text, path)
    }
}

/// The order file of view `view` in a scene folder: the CSV if present, else the JSON.
pub fn find(scene_dir: &Path, view: u32) -> Option<PathBuf> {
    [format!("{view}_order.csv"), format!("{view}_order.json")]
        .into_iter()
        .map(|name| scene_dir.join(name))
        .find(|p| p.is_file())
}

/// Writes a graph as a sim-format order CSV (numpy `savetxt` defaults: `%.18e`, `,`).
pub fn to_sim_csv(graph: &Graph) -> String {
    const ZERO: &str = "0.000000000000000000e+00";
    const MINUS_ONE: &str = "-1.000000000000000000e+00";
    let mut out = String::with_capacity(graph.len() * graph.len() * 26);
    for row in graph {
        let cells: Vec<&str> = row
            .iter()
            .map(|&c| if c == 1 { MINUS_ONE } else { ZERO })
            .collect();
        out.push_str(&cells.join(","));
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p() -> &'static Path {
        Path::new("t_order.csv")
    }

    #[test]
    fn a_byte_order_mark_is_skipped_in_csv_and_json() {
        let dir = tempfile::tempdir().unwrap();
        let csv = dir.path().join("0_order.csv");
        std::fs::write(&csv, "\u{feff}00,01\n-1,00\n").unwrap();
        assert_eq!(read(&csv).unwrap(), vec![vec![0, 0], vec![1, 0]]);
        let json = dir.path().join("0_order.json");
        let text =
            r#"{"1": {"id": 1, "parents": [{"id": 0}]}, "2": {"id": 2, "parents": [{"id": 1}]}}"#;
        std::fs::write(&json, format!("\u{feff}{text}")).unwrap();
        assert_eq!(read(&json).unwrap(), vec![vec![0, 0], vec![1, 0]]);
    }

    #[test]
    fn empty_and_single_value_files() {
        assert_eq!(parse_csv("", p()).unwrap(), Graph::new());
        assert_eq!(parse_csv("\n", p()).unwrap(), Graph::new());
        assert_eq!(
            parse_csv("0.000000000000000000e+00\n", p()).unwrap(),
            vec![vec![0]]
        );
        assert_eq!(parse_csv("00", p()).unwrap(), vec![vec![0]]);
    }

    #[test]
    fn real_format_keeps_only_minus_one() {
        let g = parse_csv("00,01\n-1,00\n", p()).unwrap();
        assert_eq!(g, vec![vec![0, 0], vec![1, 0]]);
    }

    #[test]
    fn bad_csvs_name_file_and_line() {
        let ragged = parse_csv("0,0\n0\n", p()).unwrap_err().to_string();
        assert!(
            ragged.contains("t_order.csv: line 2: ragged row"),
            "{ragged}"
        );
        let rect = parse_csv("0,0\n0,0\n0,0\n", p()).unwrap_err().to_string();
        assert!(rect.contains("not square: 3 rows of 2 columns"), "{rect}");
        let nan = parse_csv("0,x\n0,0\n", p()).unwrap_err().to_string();
        assert!(
            nan.contains("line 1: column 2: `x` is not a number"),
            "{nan}"
        );
        let two = parse_csv("0,2\n0,0\n", p()).unwrap_err().to_string();
        assert!(two.contains("not -1, 0 or 1"), "{two}");
        let unmirrored = parse_csv("00,01\n00,00\n", p()).unwrap_err().to_string();
        assert!(unmirrored.contains("mirror"), "{unmirrored}");
    }

    #[test]
    fn real_format_minus_one_cells_need_their_plus_one_mirror() {
        // Object 2 on object 1 (-1 at (1, 2)) with no +1 at (2, 1).
        let err = parse_csv("00,-1\n00,00\n", p()).unwrap_err().to_string();
        assert!(
            err.contains("t_order.csv: line 1: cell (1, 2) is -1 but its mirror (2, 1) is not +1"),
            "{err}"
        );
        // The +1 side is right, but a second -1 has no mirror (any +1 makes the file real).
        let err = parse_csv("0,1,0\n-1,0,-1\n0,0,0\n", p())
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("line 2: cell (2, 3) is -1 but its mirror (3, 2) is not +1"),
            "{err}"
        );
        // A -1 on the diagonal cannot be mirrored.
        assert!(parse_csv("-1\n", p()).is_err());
        // One-sided sim files are unchanged.
        assert_eq!(
            parse_csv("0,-1\n-1,0\n", p()).unwrap(),
            vec![vec![0, 1], vec![1, 0]]
        );
        let sim = to_sim_csv(&vec![vec![0, 1], vec![0, 0]]);
        assert_eq!(parse_csv(&sim, p()).unwrap(), vec![vec![0, 1], vec![0, 0]]);
    }

    #[test]
    fn json_parents_skip_sentinel() {
        let text =
            r#"{"1": {"id": 1, "parents": [{"id": 0}]}, "2": {"id": 2, "parents": [{"id": 1}]}}"#;
        assert_eq!(parse_json(text, p()).unwrap(), vec![vec![0, 0], vec![1, 0]]);
        let bad = parse_json(r#"{"1": {"parents": [{"id": 4}]}}"#, p())
            .unwrap_err()
            .to_string();
        assert!(bad.contains("parent 4 is not an object id"), "{bad}");
    }
}
