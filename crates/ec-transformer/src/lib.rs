//! ec-transformer
