//! mocap-export library (stub).
