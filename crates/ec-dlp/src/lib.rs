//! ec-dlp
