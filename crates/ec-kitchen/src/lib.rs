//! ec-kitchen
