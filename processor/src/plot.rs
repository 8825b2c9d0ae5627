//! SVG plots (todo).
