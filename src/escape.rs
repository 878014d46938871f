//! Escaping text for the XML and HTML reports (scan and bench reports, junit.xml).

/// `s` with `&`, `<`, `>` and `"` escaped, for XML and HTML text and attribute values.
pub fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}
