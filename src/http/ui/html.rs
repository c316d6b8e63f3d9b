//! HTML building for the dashboard: escaping, the page frame, and the few
//! formatting helpers pages share. Every text that did not come from this
//! module goes through [`esc`] before it reaches a page.

use std::fmt::Write;

/// `text` with `& < > " '` replaced by entities: safe in element content and
/// in quoted attribute values.
pub fn esc(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

/// JSON for a `<script type="application/json">` block: `<`, `>` and `&`
/// escaped as `\u003c` ... so no text inside can close the element.
pub fn script_json(value: &serde_json::Value) -> String {
    value
        .to_string()
        .replace('<', "\\u003c")
        .replace('>', "\\u003e")
        .replace('&', "\\u0026")
}

/// A number for a table cell: up to 6 significant digits, `—` when absent.
pub fn number(value: Option<f64>) -> String {
    match value {
        None => "—".into(),
        Some(x) if x != 0.0 && (x.abs() >= 1e6 || x.abs() < 1e-3) => format!("{x:.4e}"),
        Some(x) => {
            let text = format!("{x:.6}");
            let text = text.trim_end_matches('0').trim_end_matches('.');
            if text == "-0" { "0" } else { text }.to_owned()
        }
    }
}

/// Who is looking, shown in the page header.
#[derive(Debug, Clone)]
pub enum Viewer {
    /// No token is active: the dashboard (and the API) is open to anyone.
    Open,
    /// Signed in with the token `token_id` of role `role`.
    Token {
        /// Token id.
        token_id: i64,
        /// `admin` or `worker`.
        role: &'static str,
    },
}

/// A page under construction: append markup with `push`/`fmt`/`table`, then `finish`.
#[derive(Debug, Default)]
pub struct Html {
    body: String,
}

impl Html {
    /// Appends trusted markup (a literal of this crate).
    pub fn push(&mut self, markup: &str) -> &mut Html {
        self.body.push_str(markup);
        self
    }

    /// Appends formatted trusted markup; arguments must be escaped already.
    pub fn fmt(&mut self, args: std::fmt::Arguments<'_>) -> &mut Html {
        let _ = self.body.write_fmt(args);
        self
    }

    /// Appends a table: a header row of `columns` and the (already escaped) `rows`.
    pub fn table(&mut self, id: &str, columns: &[&str], rows: &[Vec<String>]) -> &mut Html {
        self.fmt(format_args!("<table id=\"{}\"><thead><tr>", esc(id)));
        for column in columns {
            self.fmt(format_args!("<th>{}</th>", esc(column)));
        }
        self.push("</tr></thead><tbody>");
        for row in rows {
            self.push("<tr>");
            for cell in row {
                self.fmt(format_args!("<td>{cell}</td>"));
            }
            self.push("</tr>");
        }
        if rows.is_empty() {
            self.fmt(format_args!(
                "<tr><td colspan=\"{}\" class=\"empty\">none</td></tr>",
                columns.len()
            ));
        }
        self.push("</tbody></table>")
    }

    /// The whole document: head with the assets, header with the navigation
    /// and the viewer, this body, and the page's data for `dashboard.js`.
    pub fn finish(self, title: &str, viewer: &Viewer, data: serde_json::Value) -> String {
        let auth = match viewer {
            Viewer::Open => "<span id=\"auth\" class=\"warn\">authentication is off: \
                no token exists, anyone who can reach this port can read (and write) \
                everything</span>"
                .to_owned(),
            Viewer::Token { token_id, role } => format!(
                "<span id=\"auth\">signed in with {role} token #{token_id} (read-only view)</span>\
                 <form method=\"post\" action=\"/ui/logout\"><button>log out</button></form>"
            ),
        };
        format!(
            "<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\">\
             <meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\
             <title>{title} · apprentice</title>\
             <link rel=\"stylesheet\" href=\"/ui/assets/uPlot.min.css\">\
             <link rel=\"stylesheet\" href=\"/ui/assets/dashboard.css\">\
             <script src=\"/ui/assets/uPlot.iife.min.js\" defer></script>\
             <script src=\"/ui/assets/dashboard.js\" defer></script></head><body>\
             <header><a class=\"brand\" href=\"/ui\">apprentice</a>\
             <nav><a href=\"/ui\">tasks</a><a href=\"/ui/runs\">runs</a></nav>{auth}</header>\
             <main><h1>{title}</h1>{body}</main>\
             <script type=\"application/json\" id=\"page-data\">{data}</script></body></html>",
            title = esc(title),
            body = self.body,
            data = script_json(&data),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn markup_characters_are_escaped() {
        assert_eq!(
            esc("<script>alert('x') & \"y\"</script>"),
            "&lt;script&gt;alert(&#39;x&#39;) &amp; &quot;y&quot;&lt;/script&gt;"
        );
        assert_eq!(esc("plain ü"), "plain ü");
    }

    #[test]
    fn script_json_cannot_close_its_element() {
        let json = script_json(&serde_json::json!({"name": "</script><b>&"}));
        assert!(!json.contains('<') && !json.contains('&'), "{json}");
        let back: serde_json::Value = serde_json::from_str(&json).unwrap();
        assert_eq!(back["name"], "</script><b>&");
    }

    #[test]
    fn numbers_are_short_and_absent_ones_dashed() {
        assert_eq!(number(None), "—");
        assert_eq!(number(Some(-1.25)), "-1.25");
        assert_eq!(number(Some(3.0)), "3");
        assert_eq!(number(Some(-0.0)), "0");
        assert_eq!(number(Some(1.5e-7)), "1.5000e-7");
        assert_eq!(number(Some(-2.5e9)), "-2.5000e9");
    }
}
