//! The paper's evaluation. Today: the statistics of its tables (section 6), success rates with
//! Wilson 95 % intervals and Fisher's exact test between two methods' 2 x 2 tables of
//! successes and failures.

pub mod stats;

pub use stats::{Counts, Z95, fisher_one_sided, fisher_two_sided, wilson};
