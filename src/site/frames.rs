//! The site's local metric frame and its place on the earth.
//!
//! A tracker calibrated to the site reports `e`, `n` in metres in the *local frame*: a plane whose
//! origin is the site origin and whose `e` axis points `rotation_deg` counter-clockwise from east
//! (0: east/north). When the origin is given (`site.origin_lat_deg`, `site.origin_lon_deg`), the
//! local frame is tied to WGS84 through the East-North-Up tangent plane at that origin (`map_3d`,
//! exact on the ellipsoid; the plane is the site's ground, heights are not used). Headings are
//! degrees clockwise from north (what GNSS, ETSI CPM and SAE SDSM report), in both frames.

use map_3d::{enu2geodetic, geodetic2enu, Ellipsoid};

/// Where the local frame is: its rotation from ENU and, when georeferenced, its WGS84 origin.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Frame {
    /// (lat, lon) of the local origin in radians; None: the site is not georeferenced.
    origin: Option<(f64, f64)>,
    /// cos and sin of the rotation from ENU to the local frame.
    cos: f64,
    sin: f64,
    rotation_rad: f64,
}

impl Frame {
    pub fn new(origin_deg: Option<(f64, f64)>, rotation_deg: f64) -> Frame {
        let r = (rotation_deg).to_radians();
        Frame {
            origin: origin_deg.map(|(lat, lon)| ((lat).to_radians(), (lon).to_radians())),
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
        let (lat0, lon0) = self.origin?;
        let (lat, lon) = ((lat_deg).to_radians(), (lon_deg).to_radians());
        let (east, north, _) = geodetic2enu(lat, lon, 0.0, lat0, lon0, 0.0, Ellipsoid::WGS84);
        Some(self.enu_to_local(east, north))
    }

    /// WGS84 (lat, lon) in degrees of a local position, None when the site is not georeferenced.
    pub fn wgs84_of_local(&self, e: f64, n: f64) -> Option<(f64, f64)> {
        let (lat0, lon0) = self.origin?;
        let (east, north) = self.local_to_enu(e, n);
        let (lat, lon, _) = enu2geodetic(east, north, 0.0, lat0, lon0, 0.0, Ellipsoid::WGS84);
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
}
