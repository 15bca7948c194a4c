"""experiments.slim_wheels: the dropped entries leave the archive and its RECORD; everything else stays byte-equal."""

import zipfile

from experiments.slim_wheels import slim_wheel

RECORD = "pkg-1.0.dist-info/RECORD"


def _wheel(path, files):
    record = "".join(f"{name},sha256=x,{len(data)}\n" for name, data in files.items()) + f"{RECORD},,\n"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for name, data in files.items():
            z.writestr(name, data)
        z.writestr(RECORD, record)


def test_slim_wheel_drops_the_prefix_from_the_archive_and_its_record(tmp_path):
    wheel = tmp_path / "pkg-1.0-py3-none-any.whl"
    kept = {"pkg/__init__.py": b"x = 1\n", "pkg/test_datasets.py": b"kept: only the folder is dropped\n"}
    _wheel(wheel, {**kept, "pkg/test_data/big.xml": b"<m/>" * 10_000, "pkg/test_data/b.xml": b"<m/>"})

    before, after = slim_wheel(wheel, ["pkg/test_data/"])

    assert after < before
    with zipfile.ZipFile(wheel) as z:
        assert sorted(z.namelist()) == sorted([*kept, RECORD])
        assert {name: z.read(name) for name in kept} == kept
        record = z.read(RECORD).decode().splitlines()
    assert [line.split(",")[0] for line in record] == [*kept, RECORD]
    assert list(tmp_path.iterdir()) == [wheel]  # no temporary file left beside it


def test_slim_wheel_leaves_a_wheel_without_the_prefix_untouched(tmp_path):
    wheel = tmp_path / "pkg-1.0-py3-none-any.whl"
    _wheel(wheel, {"pkg/__init__.py": b"x = 1\n"})
    data = wheel.read_bytes()

    assert slim_wheel(wheel, ["pkg/test_data/"]) == (len(data), len(data))
    assert wheel.read_bytes() == data
