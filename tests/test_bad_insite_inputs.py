"""Bad InSite inputs: each is one InputError naming the file, the line and the key, never a traceback.

Every case copies a small real export (../shared/data/insite) into tmp_path and corrupts one
value there; the real files are never touched.
"""

import shutil
from pathlib import Path

import numpy as np
import pytest

from infra.errors import InputError
from raytrace.insite import (
    import_insite,
    read_inputpower,
    read_p2m_table,
    read_per_path_p2m,
    read_setup,
    read_txrx,
)
from raytrace.insite_project import load_insite_project
from raytrace.paths import read_paths_p2m

from .conftest import SHARED

INSITE = SHARED / "data" / "insite"
LA = INSITE / "jmoraispk__DeepMIMO" / "la_3p5ghz" / "insite"
LA_PG = [LA / "study_area" / f"insite.pg.t001_0{s}.r004.p2m" for s in (1, 2, 3)]
LA_PL = LA / "study_area" / "insite.pl.t001_01.r004.p2m"
ROSSLYN = INSITE / "lasseufpa__5gm-rwi-simulation" / "example" / "2018_02_04_insiteproject_ita"
ROSSLYN_OUT = ROSSLYN / "outputFilesExample"
OLD_DOA = INSITE / "lasseufpa__5gm-rwi-parsing" / "example" / "iter0.doa.t001_05.r006.p2m"


def _copy(folder: Path, *sources: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for source in sources:
        shutil.copyfile(source, folder / source.name)
    return folder


def _la(tmp_path: Path, pg=tuple(LA_PG)) -> Path:
    """The LA export for receiver set 4: .txrx, .setup and the pg files ``pg``."""
    return _copy(tmp_path / "la", LA / "insite.txrx", LA / "insite.setup", *pg)


def _rosslyn(tmp_path: Path, setup: bool = True) -> Path:
    """The Rosslyn export: 10 receivers of a power file (3.2 header), its model.txrx and (if ``setup``) .setup."""
    return _copy(tmp_path / "rosslyn", ROSSLYN_OUT / "model.power.t001_01.r002.p2m", ROSSLYN / "model.txrx",
                 *([ROSSLYN / "model.setup"] if setup else []))


def _text(path: Path) -> str:
    return path.read_bytes().decode("latin-1")


def _corrupt(path: Path, old: str, new: str, at: str | None = None) -> int:
    """Replace the first ``old`` in ``path`` by ``new``; the line of ``at`` (default: of the change)."""
    text = _text(path)
    assert old in text, (path.name, old)
    index = text.index(old)
    text = text.replace(old, new, 1)
    path.write_bytes(text.encode("latin-1"))
    if at is not None:
        index = text.index(at)
    return text.count("\n", 0, index) + 1


def _set_field(path: Path, data_line: int, field: int, value: str) -> int:
    """Put ``value`` into white-space field ``field`` of the ``data_line``-th data (not ``#``) line; its line."""
    lines = _text(path).splitlines(keepends=True)
    data = [k for k, line in enumerate(lines) if line.strip() and not line.lstrip().startswith("#")]
    k = data[data_line]
    fields = lines[k].split()
    fields[field] = value
    lines[k] = " ".join(fields) + "\n"
    path.write_bytes("".join(lines).encode("latin-1"))
    return k + 1


def _refused(call, path: Path, line: int | None = None, *needles: str) -> str:
    with pytest.raises(InputError) as info:
        call()
    message = str(info.value)
    assert str(path) in message, message
    if line is not None:
        assert f"line {line}:" in message, message
    for needle in needles:
        assert needle in message, message
    assert "\n" not in message
    return message


# ---- .setup -----------------------------------------------------------------------------------

FREQUENCY = "CarrierFrequency 3500000000.000000"
BANDWIDTH = "bandwidth 10000000.000000"


@pytest.mark.parametrize("old, new, key, allowed", [
    (FREQUENCY, "CarrierFrequency nan", "CarrierFrequency", "from 1e+06 to 1e+12 Hz"),
    (FREQUENCY, "CarrierFrequency -3.5e9", "CarrierFrequency", "from 1e+06 to 1e+12 Hz"),
    (FREQUENCY, "CarrierFrequency inf", "CarrierFrequency", "from 1e+06 to 1e+12 Hz"),
    (FREQUENCY, "CarrierFrequency 3.5", "CarrierFrequency", "from 1e+06 to 1e+12 Hz"),  # GHz written as Hz
    (FREQUENCY, "CarrierFrequency", "CarrierFrequency", "from 1e+06 to 1e+12 Hz"),
    (FREQUENCY, FREQUENCY + "\nCarrierFrequency 28e9", "CarrierFrequency", "keep one"),
    (BANDWIDTH, "bandwidth nan", "bandwidth", "> 0 Hz, at most the carrier"),
    (BANDWIDTH, "bandwidth 0", "bandwidth", "> 0 Hz, at most the carrier"),
    (BANDWIDTH, "bandwidth -1e6", "bandwidth", "> 0 Hz, at most the carrier"),
    (BANDWIDTH, "bandwidth 4e9", "bandwidth", "at most the carrier"),
    ("max_reflections 3", "max_reflections 2.7", "max_reflections", "a whole number from 0 to 30"),
    ("max_reflections 3", "max_reflections -1", "max_reflections", "a whole number from 0 to 30"),
    ("max_reflections 3", "max_reflections nan", "max_reflections", "a whole number from 0 to 30"),
    ("max_reflections 3", "max_reflections 99999999999999999999", "max_reflections", "a whole number from 0 to 30"),
])
def test_bad_setup_values(tmp_path, old, new, key, allowed):
    folder = _la(tmp_path)
    setup = folder / "insite.setup"
    line = _corrupt(setup, old, new, at=new.splitlines()[-1])
    _refused(lambda: read_setup(setup), setup, line, f": {key}: ", allowed)
    _refused(lambda: import_insite(folder), setup, line, key)


def _la_project(tmp_path: Path) -> Path:
    """The LA project with its terrain only (the two .city features made inactive): quick to load."""
    folder = _copy(tmp_path / "project", LA / "insite.txrx", LA / "insite.setup", LA / "newTerrain.ter")
    for name in ("buildings", "roads"):
        _corrupt(folder / "insite.setup", f"city\nactive\nfilename ./{name}.city", f"city\ninactive\nfilename ./{name}.city")
    return folder


@pytest.mark.parametrize("old, new, key", [
    (BANDWIDTH, "bandwidth nan", "bandwidth"),
    (FREQUENCY, "CarrierFrequency nan", "CarrierFrequency"),
    ("max_reflections 3", "max_reflections 1.5", "max_reflections"),
])
def test_a_project_with_a_bad_setup_is_refused(tmp_path, old, new, key):
    folder = _la_project(tmp_path)
    line = _corrupt(folder / "insite.setup", old, new)
    _refused(lambda: load_insite_project(folder), folder / "insite.setup", line, key)


def test_a_project_states_the_defaults_it_takes(tmp_path):
    folder = _la_project(tmp_path)
    _corrupt(folder / "insite.setup", BANDWIDTH + "\n", "")
    _corrupt(folder / "insite.txrx", "NoiseFigure 3.00000\nend_<receiver>\npowerDistribution Uniform 10.00000 "
             "10.00000 inactive nosampling 10\nend_<grid>", "end_<receiver>\nend_<grid>")
    _corrupt(folder / "insite.txrx", "power 0.00000\n", "")  # BS1's
    _, scenario, info = load_insite_project(folder)
    assert scenario.radio.bandwidth_hz == 400e6 and scenario.radio.noise_figure_db == 0.0
    assert scenario.tx[0].power_dbm == 0.0 and scenario.radio.frequency_hz == 3.5e9
    notes = " | ".join(info["notes"])
    assert "no bandwidth; using 4e+08 Hz" in notes
    assert "receiver set 4 (UE_grid) gives no NoiseFigure; using 0 dB" in notes
    assert "set 1 (BS1) gives no transmit power; using 0 dBm" in notes


def test_a_project_with_a_bad_txrx_is_refused(tmp_path):
    folder = _la_project(tmp_path)
    line = _corrupt(folder / "insite.txrx", "spacing 2.50000", "spacing nan")
    _refused(lambda: load_insite_project(folder), folder / "insite.txrx", line, "spacing")


# ---- .txrx ------------------------------------------------------------------------------------

BS1_XYZ = "42.682474834960885 5.727145023178309 6.000000000000000"


@pytest.mark.parametrize("old, new, needle, at", [
    ("NoiseFigure 3.00000", "NoiseFigure nan", ": NoiseFigure: ", None),
    ("NoiseFigure 3.00000", "NoiseFigure -1", ": NoiseFigure: ", None),
    ("NoiseFigure 3.00000", "NoiseFigure 41", "from 0 to 40 dB", None),
    ("power 0.00000", "power nan", ": power: ", None),
    ("power 0.00000", "power inf", ": power: ", None),
    ("power 0.00000", "power 1e6", "from -100 to 100 dBm", None),
    ("power 0.00000", "power -1e3", "from -100 to 100 dBm", None),
    (BS1_XYZ, "nan 5.727145023178309 6.0", "finite and within +-1e+07 m", None),
    (BS1_XYZ, "42.68 inf 6.0", "finite and within +-1e+07 m", None),
    (BS1_XYZ, "42.68 5.72 1e9", "finite and within +-1e+07 m", None),
    (BS1_XYZ, "42.68 5.72", "a vertex must be 'x y z'", None),
    ("side1 200.20488", "side1 nan", ": side1: ", None),
    ("side1 200.20488", "side1 0", "> 0 and at most 1e+07 m", None),
    ("side2 141.88281", "side2 -5", ": side2: ", None),
    ("spacing 2.50000", "spacing 0", ": spacing: ", None),
    ("spacing 2.50000", "spacing -2.5", ": spacing: ", None),
    ("spacing 2.50000", "spacing nan", ": spacing: ", None),
    ("spacing 2.50000\n", "", "has no spacing", "begin_<grid> UE_grid"),
    ("project_id 2", "project_id two", ": project_id: ", None),
    ("project_id 2", "project_id 2.5", ": project_id: ", None),
    ("project_id 2", "project_id 1", "already the set on line 1", None),
    ("nVertices 1", "nVertices 2", "nVertices is 2 but 1 vertex line(s) follow", None),
    ("is_transmitter yes", "is_transmitter maybe", "must be yes or no", None),
])
def test_bad_txrx_values(tmp_path, old, new, needle, at):
    folder = _la(tmp_path)
    txrx = folder / "insite.txrx"
    line = _corrupt(txrx, old, new, at)
    _refused(lambda: read_txrx(txrx), txrx, line, needle)
    _refused(lambda: import_insite(folder), txrx, line, needle)


def test_an_unreadable_txrx_is_refused(tmp_path, monkeypatch):
    folder = _la(tmp_path)
    txrx = folder / "insite.txrx"
    open_ = Path.open

    def denied(self, *args, **kwargs):
        if self == txrx:
            raise PermissionError(13, "Permission denied", str(self))
        return open_(self, *args, **kwargs)

    monkeypatch.setattr(Path, "open", denied)  # chmod 000 does not stop root, who runs the tests here
    message = _refused(lambda: import_insite(folder), txrx, None)
    assert "permission denied" in message.lower()


def test_a_txrx_without_sets_is_refused(tmp_path):
    folder = _la(tmp_path)
    (folder / "insite.txrx").write_bytes(bytes(range(1, 256)) * 4)
    _refused(lambda: import_insite(folder), folder / "insite.txrx", None, "no transmitter or receiver set")


def test_a_bom_prefixed_txrx_is_read_or_refused_by_name(tmp_path):
    """maps.insite's parse_keyword_file is getting the BOM fix; until then the file is refused by name."""
    folder = _la(tmp_path)
    txrx = folder / "insite.txrx"
    txrx.write_bytes(b"\xef\xbb\xbf" + txrx.read_bytes())
    try:
        sets = read_txrx(txrx)
    except InputError as exc:
        assert str(txrx) in str(exc)
    else:
        assert sorted(sets) == [1, 2, 3, 4] and sets[1].name == "BS1"


# ---- p2m tables -------------------------------------------------------------------------------

ROSSLYN_POWER = ROSSLYN_OUT / "model.power.t001_01.r002.p2m"


@pytest.mark.parametrize("source, field, value, needle", [
    (ROSSLYN_POWER, 5, "nan", "received power is nan; every number must be finite"),
    (ROSSLYN_POWER, 5, "inf", "every number must be finite"),
    (ROSSLYN_POWER, 5, "500", "received power 500 dBm is out of range: allowed -250 to 100 dBm (-250: no path)"),
    (ROSSLYN_POWER, 5, "-300", "allowed -250 to 100 dBm"),
    (ROSSLYN_POWER, 1, "nan", "x is nan; every number must be finite"),
    (ROSSLYN_POWER, 3, "-inf", "z is -inf"),
    (ROSSLYN_POWER, 2, "1e8", "x y z must lie within +-1e+07 m"),
    (ROSSLYN_POWER, 4, "-1", "distance must be >= 0 m"),
    (ROSSLYN_POWER, 0, "1.5", "receiver number must be a whole number from 1 to 100000000"),
    (ROSSLYN_POWER, 0, "0", "receiver number must be a whole number from 1 to 100000000"),
    (ROSSLYN_POWER, 0, "99999999999999999999", "receiver number must be a whole number from 1 to 100000000"),
    (ROSSLYN_POWER, 0, "1", "receiver 1 appears twice (first on line"),
    (LA_PL, 5, "-500", "path loss -500 dB is out of range: allowed -50 to 250 dB (250: no path)"),
    (LA_PL, 5, "300", "allowed -50 to 250 dB"),
    (LA_PL, 5, "nan", "path loss is nan"),
    (LA_PG[0], 5, "60", "path gain 60 dB is out of range: allowed -250 to 50 dB (-250: no path)"),
    (LA_PG[0], 5, "-300", "allowed -250 to 50 dB"),
    (LA_PG[0], 5, "inf", "path gain is inf"),
])
def test_bad_p2m_rows(tmp_path, source, field, value, needle):
    path = _copy(tmp_path, source) / source.name
    line = _set_field(path, 3, field, value)
    _refused(lambda: read_p2m_table(path), path, line, needle)


def test_a_nan_power_is_reported_with_its_file_at_import(tmp_path):
    folder = _rosslyn(tmp_path)
    path = folder / "model.power.t001_01.r002.p2m"
    line = _set_field(path, 4, 5, "nan")
    _refused(lambda: import_insite(folder), path, line, "received power is nan")


def test_a_path_gain_with_the_transmit_power_above_the_bound_is_refused(tmp_path):
    folder = _la(tmp_path)
    _corrupt(folder / "insite.txrx", "power 0.00000", "power 90")  # BS1: 90 dBm, allowed
    path = folder / LA_PG[0].name
    line = _set_field(path, 59, 5, "20")  # 20 dB path gain, allowed; 110 dBm received is not
    _refused(lambda: import_insite(folder), path, line, "gives 110 dBm; received powers are at most 100 dBm",
             "set 1 in insite.txrx")


def test_a_bom_prefixed_p2m_reads_as_without(tmp_path):
    path = _copy(tmp_path, ROSSLYN_POWER) / ROSSLYN_POWER.name
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    np.testing.assert_array_equal(read_p2m_table(path).value, read_p2m_table(ROSSLYN_POWER).value)


ROSSLYN_PATHS = ROSSLYN_OUT / "model.paths.t001_01.r002.p2m"


@pytest.mark.parametrize("reader, source, data_line, field, value, needle", [
    (read_paths_p2m, ROSSLYN_PATHS, 3, 2, "nan", "every number must be finite"),  # a path's power
    (read_paths_p2m, ROSSLYN_PATHS, 5, 1, "inf", "every number must be finite"),  # an interaction point
    (read_paths_p2m, ROSSLYN_PATHS, 1, 1, "2.5", "the number of paths must be a whole number >= 0"),
    (read_paths_p2m, ROSSLYN_PATHS, 1, 0, "11", "the receiver number must be a whole number from 1 to 10"),
    (read_paths_p2m, ROSSLYN_PATHS, 3, 1, "-1", "the number of interactions must be a whole number >= 0"),
    (read_paths_p2m, ROSSLYN_PATHS, 0, 0, "nan", "every number must be finite"),
    (read_per_path_p2m, OLD_DOA, 2, 1, "nan", "every number must be finite"),
    (read_per_path_p2m, OLD_DOA, 2, 3, "-inf", "every number must be finite"),
    (read_per_path_p2m, OLD_DOA, 1, 1, "-3", "the number of paths must be a whole number >= 0"),
    (read_per_path_p2m, OLD_DOA, 2, 0, "0", "the path number must be a whole number >= 1"),
    (read_inputpower, ROSSLYN_OUT / "model.inputpower.t01.p2m", 0, 1, "nan", "a finite power >= 0 W"),
])
def test_bad_per_path_rows(tmp_path, reader, source, data_line, field, value, needle):
    path = _copy(tmp_path, source) / source.name
    line = _set_field(path, data_line, field, value)
    _refused(lambda: reader(path), path, line, needle)


# ---- arguments, exports without a .setup --------------------------------------------------------


@pytest.mark.parametrize("kwargs, flag", [
    ({"frequency_hz": float("nan")}, "--frequency-hz"),
    ({"frequency_hz": -60e9}, "--frequency-hz"),
    ({"frequency_hz": 2e12}, "--frequency-hz"),
    ({"frequency_hz": "60e9"}, "--frequency-hz"),
    ({"frequency_hz": 5e6}, "--frequency-hz"),  # below the .setup's 10 MHz bandwidth
    ({"bandwidth_hz": 0.0}, "--bandwidth-hz"),
    ({"bandwidth_hz": float("inf")}, "--bandwidth-hz"),
    ({"bandwidth_hz": 4e9}, "--bandwidth-hz"),  # above the .setup's 3.5 GHz carrier
    ({"frequency_hz": 2e6, "bandwidth_hz": 3e6}, "--bandwidth-hz"),
    ({"tx_power_dbm": float("nan")}, "--tx-power-dbm"),
    ({"tx_power_dbm": 300.0}, "--tx-power-dbm"),
    ({"noise_figure_db": -1.0}, "--noise-figure-db"),
    ({"noise_figure_db": 41.0}, "--noise-figure-db"),
    ({"noise_figure_db": float("nan")}, "--noise-figure-db"),
])
def test_bad_arguments_name_their_flag(tmp_path, kwargs, flag):
    folder = _la(tmp_path)
    with pytest.raises(InputError) as info:
        import_insite(folder, **kwargs)
    assert str(info.value).startswith(f"{flag}: ") and "\n" not in str(info.value)


def test_an_export_without_a_setup_needs_the_flags(tmp_path):
    folder = _rosslyn(tmp_path, setup=False)
    _refused(lambda: import_insite(folder), folder, None, "--frequency-hz and --bandwidth-hz")
    _refused(lambda: import_insite(folder, frequency_hz=60e9), folder, None, "give --bandwidth-hz")
    cm = import_insite(folder, frequency_hz=60e9, bandwidth_hz=1e6)
    assert cm.frequency_hz == 60e9 and cm.bandwidth_hz == 1e6 and cm.rx_power_dbm[0, 0, 0] == pytest.approx(-143.281)
    assert cm.meta["frequency_from"] == "--frequency-hz" and cm.meta["bandwidth_from"] == "--bandwidth-hz"
    assert cm.meta["setup"] is None


def test_the_flags_override_the_setup_and_say_so(tmp_path):
    folder = _rosslyn(tmp_path)
    cm = import_insite(folder, bandwidth_hz=20e6)
    assert cm.bandwidth_hz == 20e6 and cm.frequency_hz == 60e9
    assert cm.meta["bandwidth_from"] == "--bandwidth-hz (instead of 1e+06 Hz in model.setup)"
    assert cm.meta["frequency_from"] == "CarrierFrequency in model.setup"


def test_a_setup_without_bandwidth_asks_for_the_flag(tmp_path):
    folder = _rosslyn(tmp_path)
    _corrupt(folder / "model.setup", "bandwidth 1000000.000\n", "")
    _refused(lambda: import_insite(folder), folder, None, "model.setup has no bandwidth: give --bandwidth-hz")
    assert import_insite(folder, bandwidth_hz=1e6).meta["bandwidth_from"] == "--bandwidth-hz"


# ---- transmitters without files ---------------------------------------------------------------


def test_an_active_transmitter_without_files_is_refused(tmp_path):
    folder = _la(tmp_path, pg=(LA_PG[0], LA_PG[2]))  # BS2's pg file to the grid is missing
    _refused(lambda: import_insite(folder), folder, None, "transmitter set 2 (BS2) sends to receiver set 4",
             "insite.pg.t001_02.r004.p2m", "--tx-sets 1,3")
    cm = import_insite(folder, tx_sets=[1, 3])
    assert cm.tx_names.tolist() == ["BS1", "BS3"] and cm.meta["tx_sets"] == [1, 3]
    assert import_insite(_la(tmp_path / "all")).tx_names.tolist() == ["BS1", "BS2", "BS3"]


def test_a_set_with_a_point_without_files_is_refused(tmp_path):
    folder = _rosslyn(tmp_path)
    _corrupt(folder / "model.txrx", "nVertices 1\n746.000000000000000 560.000000000000000 5.000000000000000\n",
             "nVertices 2\n746.000000000000000 560.000000000000000 5.000000000000000\n750.0 560.0 5.0\n")
    _refused(lambda: import_insite(folder), folder, None, "transmitter set 1 (Tx) point 2 of 2",
             "model.power.t002_01.r002.p2m", "no transmitter set has a file for every point")
    with pytest.raises(InputError, match=r"^--tx-sets: transmitter set 1 \(Tx\) point 2 of 2 .*leave set 1 out"):
        import_insite(folder, tx_sets=[1])


def test_an_export_reached_through_a_symbolic_link_imports(tmp_path):
    """The .txrx the .setup names is found by name inside the folder as given, not resolved out of
    it (a data folder reached through a link used to end in a ValueError traceback)."""
    folder = _la(tmp_path / "real")
    (tmp_path / "link").symlink_to(tmp_path / "real")
    through_link = import_insite(tmp_path / "link" / folder.name)
    direct = import_insite(folder)
    assert np.array_equal(through_link.rx_power_dbm, direct.rx_power_dbm)
    assert through_link.meta["txrx"] == direct.meta["txrx"] == "insite.txrx"
