"""The D3G relationship-reasoning metrics, computed by the Rust crate d3g-metrics.

`evaluate` scores records given as Python objects (numpy arrays accepted) or read by
`load_jsonl`, `evaluate_jsonl` an interchange JSON Lines file, `Evaluator` records one at a
time. Every report is the dict that `json.load` makes of `d3g eval --json` for the same
input, and every error message is the one `d3g eval` prints (records given as objects are
named `record <n>`, counting from 1).
"""

import os
import pathlib
from typing import Any, Dict, Iterable, Mapping, Optional, Union, final

__all__ = ["evaluate", "evaluate_jsonl", "load_jsonl", "Records", "Evaluator", "__version__"]

__version__: str

_Report = Dict[str, Any]
"""The report: keys `protocol`, `config`, `subsets` (one group per subset) and `overall`;
each group holds the metrics of docs/metrics.md (fractions in [0, 1], None where undefined)."""

_Record = Mapping[str, Any]
"""`{"image_id": str, "subset": str | None (optional), "gt": {"boxes", "labels", "graph"},
"pred": {"boxes", "labels", "scores", "graph"}}`; lists or numpy arrays."""

def evaluate(
    records: Union[Iterable[_Record], "Records"],
    protocol: str = "d3g",
    score_thresh: float = 0.5,
    classless: bool = False,
    rank_by_edge_prob: bool = False,
) -> _Report:
    """Scores interchange records and returns the report of `d3g eval --json`.

    `records` is an iterable of dicts in the interchange format (docs/metrics.md, "Input").
    Wherever it has a list or a number, a numpy array or scalar of any int, float or bool
    dtype is accepted: boxes (N, 4), labels (N,), scores (N,), graphs (N, N). In the labels
    and the GT graph, a whole-number float or a boolean of an array is that integer.

    `records` may also be the `Records` of `load_jsonl(path)`: they are checked and scored
    in parallel, and the report and the errors (which then name the file and the line) are
    those of `evaluate_jsonl(path)`.

    `protocol` ("d3g" or "clean"), `score_thresh`, `classless` and `rank_by_edge_prob` are
    `d3g eval --protocol`, `--score-thresh`, `--classless` and `--rank-by-edge-prob`.

    Raises ValueError (invalid setting, a record that does not parse or fails a check, a
    repeated `image_id`, no record) with the message of `d3g eval`, e.g.
    ``record 3: image "x": field `pred.scores[0]`: is NaN``.
    """

def evaluate_jsonl(
    path: Union[str, "os.PathLike[str]"],
    protocol: str = "d3g",
    score_thresh: float = 0.5,
    classless: bool = False,
    rank_by_edge_prob: bool = False,
) -> _Report:
    """Scores an interchange JSON Lines file as `d3g eval --input PATH` and returns the
    report of `d3g eval --json`.

    Raises ValueError with the message of `d3g eval` (file, line, field), and OSError
    (FileNotFoundError, ...) when the file cannot be read.
    """

def load_jsonl(path: Union[str, "os.PathLike[str]"]) -> "Records":
    """Reads and parses an interchange JSON Lines file into `Records`, without checking or
    scoring them; `evaluate(records)` then returns what `evaluate_jsonl(path)` returns. Lets
    the scoring be timed (or repeated with other options) apart from reading the file.

    Raises ValueError for a line that is not a valid JSON record or a file without records,
    and OSError (FileNotFoundError, ...) when the file cannot be read, with the messages of
    `d3g eval`.
    """

@final
class Records:
    """The records of an interchange JSON Lines file, parsed and kept in Rust (immutable):
    what `load_jsonl` returns and `evaluate` accepts."""

    @property
    def path(self) -> "pathlib.Path":
        """The file they were read from."""
    def __len__(self) -> int:
        """Number of records."""

@final
class Evaluator:
    """Scores records one at a time; `summary()` returns what `evaluate` returns for the
    same records in the same order.

    The options are those of `evaluate` (an invalid one raises ValueError here).
    `summary()` ends the evaluation: later calls return the same report and `add` raises
    RuntimeError.
    """

    def __new__(
        cls,
        protocol: str = "d3g",
        score_thresh: float = 0.5,
        classless: bool = False,
        rank_by_edge_prob: bool = False,
    ) -> "Evaluator": ...
    def add(
        self,
        image_id: str,
        gt: Mapping[str, Any],
        pred: Mapping[str, Any],
        subset: Optional[str] = None,
    ) -> None:
        """Checks and scores one image (`gt`: boxes, labels, graph; `pred`: boxes, labels,
        scores, graph). Raises ValueError as `evaluate` does, naming the record
        `record <n>` where n - 1 records were added; a refused record is not added. Raises
        RuntimeError after `summary()`."""
    def summary(self) -> _Report:
        """The report of the images added. Ends the evaluation; a second call returns the
        same report. Raises ValueError when no image was added (the evaluator stays open)."""
    def __len__(self) -> int:
        """Number of images added."""
