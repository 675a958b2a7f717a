//! ec-render
