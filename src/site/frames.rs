//! The site's local metric frame and its place on the earth.
//!
//! A tracker calibrated to the site reports `e`, `n` in metres in the *local frame*: a plane whose
//! origin is the site origin and whose `e` axis points `rotation_deg` counter-clockwise from east
//! (0: east/north). When the origin is given (`site.origin_lat_deg`, `site.origin_lon_deg`), the
//! local frame is tied to WGS84 through the East-North-Up tangent plane at that origin (`map_3d`,
//! exact on the ellipsoid; the plane is the site's ground, heights are not used). Headings are
//! degrees clockwise from north (what GNSS, ETSI CPM and SAE SDSM report), in both frames.

use map_3d::{ecef2geodetic, geodetic2ecef, geodetic2enu, Ellipsoid};

/// Where the local frame is: its rotation from ENU and, when georeferenced, its WGS84 origin.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Frame {
    /// The local origin on the earth; None: the site is not georeferenced.
    origin: Option<Origin>,
    /// cos and sin of the rotation from ENU to the local frame.
    cos: f64,
    sin: f64,
    rotation_rad: f64,
}

/// The site origin (radians), its ECEF position and the trigonometry of its tangent plane, computed
/// once: every predicted point is turned into lat/lon, and `map_3d::enu2geodetic` would redo the
/// origin's part (six trigonometric calls) for each (`examples/bench_site.rs` times it).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Origin {
    lat: f64,
    lon: f64,
    ecef: (f64, f64, f64),
    sin_lat: f64,
    cos_lat: f64,
    sin_lon: f64,
    cos_lon: f64,
}

impl Origin {
    fn new(lat: f64, lon: f64) -> Origin {
        Origin {
            lat,
            lon,
            ecef: geodetic2ecef(lat, lon, 0.0, Ellipsoid::WGS84),
            sin_lat: lat.sin(),
            cos_lat: lat.cos(),
            sin_lon: lon.sin(),
            cos_lon: lon.cos(),
        }
    }

    /// ECEF of a point on the tangent plane (east, north; up = 0): the plane's axes in ECEF.
    fn ecef_of(&self, east: f64, north: f64) -> (f64, f64, f64) {
        let o = self;
        (
            o.ecef.0 - o.sin_lon * east - o.sin_lat * o.cos_lon * north,
            o.ecef.1 + o.cos_lon * east - o.sin_lat * o.sin_lon * north,
            o.ecef.2 + o.cos_lat * north,
        )
    }
}

impl Frame {
    pub fn new(origin_deg: Option<(f64, f64)>, rotation_deg: f64) -> Frame {
        let r = (rotation_deg).to_radians();
        Frame {
            origin: origin_deg.map(|(lat, lon)| Origin::new(lat.to_radians(), lon.to_radians())),
            cos: r.cos(),
            sin: r.sin(),
            rotation_rad: r,
        }
    }

    /// The frame `[site]` describes.
    pub fn of(cfg: &crate::config::SiteConfig) -> Frame {
        Frame::new(cfg.origin_lat_deg.zip(cfg.origin_lon_deg), cfg.rotation_deg)
    }

    pub fn georeferenced(&self) -> bool {
        self.origin.is_some()
    }

    /// Local (e, n) of an ENU point: the ENU axes rotated by `-rotation`.
    fn enu_to_local(&self, east: f64, north: f64) -> (f64, f64) {
        (
            self.cos * east + self.sin * north,
            -self.sin * east + self.cos * north,
        )
    }

    fn local_to_enu(&self, e: f64, n: f64) -> (f64, f64) {
        (self.cos * e - self.sin * n, self.sin * e + self.cos * n)
    }

    /// Local (e, n) of a WGS84 position (degrees), None when the site is not georeferenced.
    pub fn local_of_wgs84(&self, lat_deg: f64, lon_deg: f64) -> Option<(f64, f64)> {
        let o = self.origin?;
        let (lat, lon) = ((lat_deg).to_radians(), (lon_deg).to_radians());
        let (east, north, _) = geodetic2enu(lat, lon, 0.0, o.lat, o.lon, 0.0, Ellipsoid::WGS84);
        Some(self.enu_to_local(east, north))
    }

    /// WGS84 (lat, lon) in degrees of a local position, None when the site is not georeferenced.
    pub fn wgs84_of_local(&self, e: f64, n: f64) -> Option<(f64, f64)> {
        let o = self.origin?;
        let (east, north) = self.local_to_enu(e, n);
        let (x, y, z) = o.ecef_of(east, north);
        let (lat, lon, _) = ecef2geodetic(x, y, z, Ellipsoid::WGS84);
        Some((lat.to_degrees(), lon.to_degrees()))
    }

    /// The local direction (unit vector) of a heading in degrees clockwise from north.
    pub fn heading_dir(&self, heading_deg: f64) -> (f64, f64) {
        // ENU: clockwise from north is the angle (90 - heading) counter-clockwise from east
        let a = (90.0 - heading_deg).to_radians() - self.rotation_rad;
        (a.cos(), a.sin())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wgs84_round_trip_is_exact_to_the_millimetre_across_a_site() {
        let f = Frame::new(Some((37.8367, -122.2994)), 23.0);
        for (e, n) in [(0.0, 0.0), (1500.0, -800.0), (-2500.0, 2500.0)] {
            let (lat, lon) = f.wgs84_of_local(e, n).unwrap();
            let (e2, n2) = f.local_of_wgs84(lat, lon).unwrap();
            assert!((e - e2).hypot(n - n2) < 1e-3, "{e},{n} -> {e2},{n2}");
        }
        // 1 km north of the origin is ~0.009 degrees of latitude
        let g = Frame::new(Some((52.0, 4.0)), 0.0);
        let (lat, lon) = g.wgs84_of_local(0.0, 1000.0).unwrap();
        assert!((lat - 52.0 - 0.008_99).abs() < 2e-5 && (lon - 4.0).abs() < 1e-9);
        assert_eq!(Frame::new(None, 0.0).wgs84_of_local(1.0, 1.0), None);
    }

    #[test]
    fn headings_rotate_with_the_frame() {
        let f = Frame::new(None, 0.0);
        let (x, y) = f.heading_dir(90.0); // due east
        assert!((x - 1.0).abs() < 1e-12 && y.abs() < 1e-12);
        let r = Frame::new(None, 90.0); // local e points north
        let (x, y) = r.heading_dir(0.0); // due north = local +e
        assert!((x - 1.0).abs() < 1e-12 && y.abs() < 1e-12);
    }

    #[test]
    fn the_precomputed_origin_is_map_3d_s_enu_to_geodetic() {
        let f = Frame::new(Some((37.8367, -122.2994)), 30.0);
        let o = f.origin.unwrap();
        for (e, n) in [(0.0, 0.0), (1500.0, -700.0), (-9000.0, 9000.0), (3.5, 0.25)] {
            let (east, north) = f.local_to_enu(e, n);
            let (lat, lon, _) =
                map_3d::enu2geodetic(east, north, 0.0, o.lat, o.lon, 0.0, Ellipsoid::WGS84);
            let (a, b) = f.wgs84_of_local(e, n).unwrap();
            assert!((a - lat.to_degrees()).abs() < 1e-11, "{e} {n}: lat {a}");
            assert!((b - lon.to_degrees()).abs() < 1e-11, "{e} {n}: lon {b}");
        }
    }
}
