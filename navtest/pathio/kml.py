"""KML (OGC 2.2, read with lxml): every Placemark's LineString, Polygon (outer boundary),
LinearRing, Point and gx:Track, also inside MultiGeometry. A feature's name is its
Placemark's <name>; the parts of a MultiGeometry are named NAME[i]. Coordinates are
"lon,lat[,alt]" tuples; gx:coord is "lon lat alt"."""

from __future__ import annotations

from lxml import etree

from navtest.pathio.base import Feature, PathFileError, make_feature, parse_float

_PARSER = etree.XMLParser(resolve_entities=False, no_network=True, huge_tree=False)


def _local(tag: object) -> str:
    return etree.QName(tag).localname if isinstance(tag, str) else ""


def parse_xml(data: bytes, source: str) -> etree._Element:
    """The root element of an XML document (no entities, no network), or PathFileError."""
    try:
        return etree.fromstring(data, parser=_PARSER)
    except (etree.XMLSyntaxError, ValueError) as e:
        raise PathFileError(f"{source}: invalid XML: {str(e)[:200]}") from None


def _tuples(text: str, source: str, name: str | None) -> tuple[list[float], list[float]]:
    lat: list[float] = []
    lon: list[float] = []
    for tup in text.split():
        parts = tup.split(",")
        if len(parts) < 2:
            raise PathFileError(
                f"{source}: feature {name!r}: coordinate {tup!r}: expected lon,lat[,alt]"
            )
        lon.append(parse_float(parts[0], source, f"feature {name!r} coordinates"))
        lat.append(parse_float(parts[1], source, f"feature {name!r} coordinates"))
    return lat, lon


def _child(el: etree._Element, name: str) -> etree._Element | None:
    for c in el:
        if _local(c.tag) == name:
            return c
    return None


def _coords_of(el: etree._Element | None) -> str:
    c = None if el is None else _child(el, "coordinates")
    return "" if c is None else "".join(c.itertext())


def _geometries(el: etree._Element) -> list[etree._Element]:
    out: list[etree._Element] = []
    for c in el:
        t = _local(c.tag)
        if t in ("Point", "LineString", "LinearRing", "Polygon", "Track"):
            out.append(c)
        elif t in ("MultiGeometry", "MultiTrack"):
            out += _geometries(c)
    return out


def read(root: etree._Element, source: str) -> list[Feature]:
    """Features of a KML document's Placemarks, in document order."""
    out: list[Feature] = []
    for pm in root.iter():
        if _local(pm.tag) != "Placemark":
            continue
        n = _child(pm, "name")
        name = ("".join(n.itertext()).strip() or None) if n is not None else None
        geoms = _geometries(pm)
        for i, g in enumerate(geoms):
            gname = f"{name}[{i}]" if name and len(geoms) > 1 else name
            t = _local(g.tag)
            if t == "Track":
                lat: list[float] = []
                lon: list[float] = []
                for c in g:
                    if _local(c.tag) == "coord":
                        parts = "".join(c.itertext()).split()
                        if len(parts) < 2:
                            raise PathFileError(
                                f"{source}: feature {gname!r}: gx:coord {parts!r}: "
                                "expected 'lon lat alt'"
                            )
                        lon.append(parse_float(parts[0], source, f"feature {gname!r} gx:coord"))
                        lat.append(parse_float(parts[1], source, f"feature {gname!r} gx:coord"))
                out.append(make_feature(source, gname, "line", lat, lon))
                continue
            if t == "Polygon":
                outer = _child(g, "outerBoundaryIs")
                ring = None if outer is None else _child(outer, "LinearRing")
                lat, lon = _tuples(_coords_of(ring), source, gname)
                out.append(make_feature(source, gname, "polygon", lat, lon))
                continue
            lat, lon = _tuples(_coords_of(g), source, gname)
            geometry = {"Point": "point", "LineString": "line", "LinearRing": "polygon"}[t]
            out.append(make_feature(source, gname, geometry, lat, lon))
    return out
