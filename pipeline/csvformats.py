"""The CSV formats a phone recording may come in, told apart by the header line.

``contract``
    ``time_s,ax_mps2,ay_mps2,az_mps2``; UNIX epoch stamps as the phone wrote
    them (CONTRACT §1).
``phyphox``
    ``"Time (s)","Acceleration x (m/s^2)","Acceleration y (m/s^2)","Acceleration z (m/s^2)"``,
    time in seconds from the start. phyphox's "Acceleration with g" export
    usually adds a fifth ``"Absolute acceleration (m/s^2)"`` column, which is
    derived from the other three and ignored. Besides the comma/decimal-point
    CSV of the contract, the app's export dialog offers tab- and
    semicolon-separated variants (the latter with decimal commas); those are
    read too.
``sensor-kinetics``
    Sensor Kinetics Pro, the app of the seed's experiments (seed Ch. 4):
    ``time,X_value,Y_value,Z_value``, time in seconds from the start, or its
    locale variant with ``;`` separators and ``,`` decimal marks. Its values
    are m/s^2: the app shows Android's accelerometer events, whose unit is
    m/s^2, and no g export option is known, so no unit option is offered. A
    file whose median |a| is near 1 instead of near g gets a warning (see
    ``pipeline.io.PhoneRecording.warnings``) rather than a silent factor of 9.8.

For the two app formats time counts seconds from the start
(:func:`pipeline.io.read_recording` adds the metadata's ``start_epoch_s``).
"""

from __future__ import annotations

import numpy as np

from pipeline import contract

__all__ = ["SOURCE_FORMATS", "detect_format", "parse_rows", "split_header"]

SOURCE_FORMATS = ("contract", "phyphox", "sensor-kinetics")

_PHYPHOX_FIELDS = (
    "time (s)",
    "acceleration x (m/s^2)",
    "acceleration y (m/s^2)",
    "acceleration z (m/s^2)",
)
_PHYPHOX_ABSOLUTE = "absolute acceleration (m/s^2)"
_SENSOR_KINETICS_FIELDS = ("time", "x_value", "y_value", "z_value")


def split_header(line: str) -> tuple[str, list[str]]:
    """The delimiter of a header line and its fields (quotes and blanks stripped)."""
    for delimiter in (";", "\t", ","):
        if delimiter in line:
            fields = [f.strip().strip('"').strip().lower() for f in line.split(delimiter)]
            return delimiter, fields
    return ",", [line.strip().strip('"').strip().lower()]


def detect_format(header: str, where: str) -> tuple[str, str, int]:
    """(source_format, delimiter, number of columns) from a CSV header line."""
    if header.strip() == contract.CSV_HEADER:
        return "contract", ",", 4
    delimiter, fields = split_header(header)
    if tuple(fields) == _PHYPHOX_FIELDS:
        return "phyphox", delimiter, 4
    if tuple(fields) == (*_PHYPHOX_FIELDS, _PHYPHOX_ABSOLUTE):
        return "phyphox", delimiter, 5
    if tuple(fields) == _SENSOR_KINETICS_FIELDS and delimiter in (",", ";"):
        return "sensor-kinetics", delimiter, 4
    raise ValueError(
        f"{where}: header {header.strip()!r} is none of the known formats: contract "
        f"{contract.CSV_HEADER!r}, a phyphox acceleration export, or a Sensor Kinetics "
        "export 'time,X_value,Y_value,Z_value'"
    )


def parse_rows(
    rows: list[str], line_numbers: list[int], delimiter: str, n_columns: int, where: str
) -> np.ndarray:
    """Parse data rows into an (n, n_columns) float array; ValueError naming the bad line."""
    try:
        data = np.loadtxt(rows, delimiter=delimiter, ndmin=2, dtype=float, comments=None)
    except ValueError:
        data = None
    if data is None or data.shape[1] != n_columns:
        # Slow path, only to name the first bad line in the error.
        for row, line_no in zip(rows, line_numbers, strict=True):
            cells = row.split(delimiter)
            if len(cells) != n_columns:
                raise ValueError(
                    f"{where}: line {line_no} has {len(cells)} columns, expected {n_columns} "
                    f"({row.strip()!r})"
                ) from None
            try:
                [float(c) for c in cells]
            except ValueError:
                raise ValueError(
                    f"{where}: line {line_no} is not {n_columns} numbers ({row.strip()!r})"
                ) from None
        raise ValueError(f"{where}: rows could not be read as {n_columns} numbers")
    return data
