"""Coordinate reference systems of two scans: are they the same, and what to say when not.

A CRS here is the dict :func:`rotorreg.io.read_crs` returns: ``{"epsg", "name", "units", "wkt",
"source"}``. No projection library is used: two CRSs are the same when both have EPSG codes and the
codes are equal, else when both have WKT text equal up to white space, else when both have the same
GeoTIFF keys and parameters. Anything else (different codes,
different WKT, one with a code and the other a WKT without one) is a mismatch: rotorreg cannot
reproject, so a rigid transform between different CRSs would be meaningless.
"""

from __future__ import annotations

from .errors import InputError

__all__ = ["describe", "same_crs", "check_crs", "CrsMismatchError"]


class CrsMismatchError(InputError):
    """The two files declare different coordinate reference systems (exit code 1)."""


def describe(crs: dict) -> str:
    """A short name of a CRS for a message: ``EPSG:2994 (NAD83(HARN) / Oregon North)``."""
    parts = []
    if crs.get("epsg") is not None:
        parts.append(f"EPSG:{crs['epsg']}")
    if crs.get("name"):
        parts.append(f"({crs['name']})" if parts else repr(crs["name"]))
    if not parts and crs.get("wkt"):
        wkt = " ".join(crs["wkt"].split())
        parts.append("WKT " + (wkt if len(wkt) <= 60 else wkt[:57] + "..."))
    return " ".join(parts) or "an unnamed CRS"


def _normal_wkt(text: str) -> str:
    return "".join(text.split())


def same_crs(a: dict, b: dict) -> bool:
    """True when two declared CRSs are the same (equal EPSG codes, else equal WKT up to white space, else
    equal GeoTIFF keys)."""
    if a.get("epsg") is not None and b.get("epsg") is not None:
        return a["epsg"] == b["epsg"]
    if a.get("wkt") and b.get("wkt"):
        return _normal_wkt(a["wkt"]) == _normal_wkt(b["wkt"])
    if a.get("geotiff") and b.get("geotiff"):
        return a["geotiff"] == b["geotiff"]
    return False


def check_crs(source: str, a: dict | None, target: str, b: dict | None, *, ignore: bool = False) -> list[str]:
    """Refuse to align files in different CRSs; return the warnings to report.

    Parameters
    ----------
    source, target : str
        The file names, for the messages.
    a, b : dict or None
        Their declared CRSs (``None``: the file declares none).
    ignore : bool
        Warn instead of raising (``--ignore-crs``).

    Raises
    ------
    CrsMismatchError
        Both files declare a CRS and they differ, and ``ignore`` is false.
    """
    if a is None and b is None:
        return []
    if a is None or b is None:
        which, other, crs = (target, source, b) if a is None else (source, target, a)
        return [f"{which} declares the CRS {describe(crs)}, {other} declares none: the transform assumes both "
                "are in it"]
    if same_crs(a, b):
        return []
    message = (f"{source} is in {describe(a)} and {target} is in {describe(b)}: a rigid transform between "
               "different coordinate reference systems is meaningless (rotorreg does not reproject)")
    if ignore:
        return [message + "; aligned anyway (--ignore-crs)"]
    raise CrsMismatchError(message + "; reproject one file, or pass --ignore-crs if they are the same")
