"""GeoMoLa."""
