"""erl.run.tables.save_table: columns in first-seen order, missing values empty, floats rounded or exact."""

import csv

from erl.run.tables import save_table


def test_columns_missing_values_and_digits(tmp_path):
    rows = [{"mode": "a", "x": 0.1 + 0.2}, {"mode": "b", "n": 3}]
    with open(save_table(tmp_path / "sub" / "t.csv", rows)) as f:
        assert list(csv.reader(f)) == [["mode", "x", "n"], ["a", "0.3", ""], ["b", "", "3"]]
    with open(save_table(tmp_path / "exact.csv", rows, digits=None)) as f:
        read = list(csv.DictReader(f))
    assert float(read[0]["x"]) == 0.1 + 0.2  # every digit: 0.30000000000000004
    with open(save_table(tmp_path / "two.csv", [{"x": 1234.5678}], digits=2)) as f:
        assert f.read().splitlines() == ["x", "1.2e+03"]
