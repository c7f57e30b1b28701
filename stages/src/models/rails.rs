//! The rail irregularity components from the four track channels (Eq. 5.6; docs/conventions.md
//! 4, where Eq. 2.1's last line has a typo): the one place the project computes them,
//! for the twin's truth and for the simulation's input alike.
//!
//! y_left = alignment + gauge/2, y_right = alignment - gauge/2,
//! z_left = vertical + cross level/2, z_right = vertical - cross level/2.

#[derive(Debug, Clone, PartialEq)]
pub struct RailComponents {
    pub y_left_mm: Vec<f64>,
    pub y_right_mm: Vec<f64>,
    pub z_left_mm: Vec<f64>,
    pub z_right_mm: Vec<f64>,
}

pub fn rail_components(alignment_mm: &[f64], vertical_mm: &[f64], gauge_mm: &[f64], cross_level_mm: &[f64]) -> RailComponents {
    let plus = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x + 0.5 * y).collect();
    let minus = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x - 0.5 * y).collect();
    RailComponents {
        y_left_mm: plus(alignment_mm, gauge_mm),
        y_right_mm: minus(alignment_mm, gauge_mm),
        z_left_mm: plus(vertical_mm, cross_level_mm),
        z_right_mm: minus(vertical_mm, cross_level_mm),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_wider_gauge_moves_the_rails_apart_and_a_raised_left_rail_lifts_it() {
        let r = rail_components(&[1.0], &[0.5], &[0.4], &[0.2]);
        assert_eq!((r.y_left_mm[0], r.y_right_mm[0]), (1.2, 0.8));
        assert_eq!((r.z_left_mm[0], r.z_right_mm[0]), (0.6, 0.4));
    }
}
