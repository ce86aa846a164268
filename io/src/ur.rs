//! The UR bridge (in progress).
