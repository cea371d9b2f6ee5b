"""Instruction cleaning: the paper's rule and its flags, on the edge cases annotators produce."""

from __future__ import annotations

import pyarrow as pa
import pytest

from ltdata.errors import LtdataError
from ltdata.labels.text import TEXT_RULE_VERSION, clean_array, clean_text, clean_with_spec, cleaning_spec


@pytest.mark.parametrize("raw, cleaned", [
    ("push the red star to the top left corner", "push the red star to the top left corner"),
    ("Push the “red star” up!!", "Push the red star up"),  # unicode quotes, case kept by default
    ("don’t move the ‘blue cube’", "dont move the blue cube"),  # apostrophes deleted
    ("move the staryellow to top-left", "move the staryellow to top left"),  # typos stay, hyphen -> space
    ("  slide   the\tgreen\ncube  ", "slide the green cube"),  # extra whitespace
    ("push\u00a0the\u3000moon", "push the moon"),  # unicode spaces
    ("push 👉 the red moon 🙂", "push 👉 the red moon 🙂"),  # emoji are not punctuation
    ("...?!", ""),  # only punctuation -> empty (rejected by relabel-join)
    ("x$y+z<w>", "x y z w"),  # ASCII symbols of string.punctuation
    ("move it 2 cm…", "move it 2 cm"),  # ellipsis
    ("schiebe den Würfel — nach links", "schiebe den Würfel nach links"),
])
def test_paper_rule(raw, cleaned):
    assert clean_text(raw) == cleaned


def test_flags_nfkc_and_lowercase():
    assert clean_text("ＰＵＳＨ the ﬁrst block") == "ＰＵＳＨ the ﬁrst block"
    assert clean_text("ＰＵＳＨ the ﬁrst block", nfkc=True) == "PUSH the first block"
    assert clean_text("ＰＵＳＨ the Red Star!", nfkc=True, lowercase=True) == "push the red star"
    assert clean_text("Red STAR", lowercase=True) == "red star"


def test_array_keeps_nulls_and_order_on_repeats():
    arr = pa.array(["B!", None, "a.", "B!", "a."])
    assert clean_array(arr).to_pylist() == ["B", None, "a", "B", "a"]


def test_spec_roundtrip_and_version_guard():
    spec = cleaning_spec(nfkc=True, lowercase=False)
    assert spec["version"] == TEXT_RULE_VERSION
    assert clean_with_spec(pa.array(["ＡＢ!"]), spec).to_pylist() == ["AB"]
    with pytest.raises(LtdataError, match="rule v"):
        clean_with_spec(pa.array(["x"]), {**spec, "version": TEXT_RULE_VERSION + 1})


def test_store_records_the_cleaning(tmp_path):
    from ltdata.store import Store, StoreInfo, atomic_write_json

    store = Store.create(tmp_path / "s", StoreInfo(control_rate_hz=5.0, pipeline={}))
    assert store.text_cleaning() is None
    atomic_write_json(store.root / "segments.json", {"text_cleaning": cleaning_spec(False, True)})
    assert clean_with_spec(pa.array(["Push!"]), store.text_cleaning()).to_pylist() == ["push"]
