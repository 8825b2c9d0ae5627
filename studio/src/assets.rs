//! The page and everything it loads, embedded in the binary (the studio works with no internet).

/// The page itself (its inline import map is allowed by hash in the Content Security Policy).
pub const INDEX_HTML: &str = include_str!("../web/index.html");

/// (URL path, content type, bytes).
pub const ASSETS: &[(&str, &str, &[u8])] = &[
    ("/", "text/html; charset=utf-8", INDEX_HTML.as_bytes()),
    ("/style.css", "text/css; charset=utf-8", include_bytes!("../web/style.css")),
    ("/app.js", "text/javascript; charset=utf-8", include_bytes!("../web/app.js")),
    ("/skeleton.js", "text/javascript; charset=utf-8", include_bytes!("../web/skeleton.js")),
    ("/panel.js", "text/javascript; charset=utf-8", include_bytes!("../web/panel.js")),
    ("/vendor/three/three.module.js", "text/javascript; charset=utf-8", include_bytes!("../web/vendor/three/three.module.js")),
    ("/vendor/three/three.core.js", "text/javascript; charset=utf-8", include_bytes!("../web/vendor/three/three.core.js")),
    (
        "/vendor/three/addons/controls/OrbitControls.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../web/vendor/three/addons/controls/OrbitControls.js"),
    ),
    ("/vendor/three/LICENSE", "text/plain; charset=utf-8", include_bytes!("../web/vendor/three/LICENSE")),
];

/// The vendored three.js version (studio/web/vendor/three/VERSION).
pub const THREE_VERSION: &str = include_str!("../web/vendor/three/VERSION");

pub fn find(path: &str) -> Option<(&'static str, &'static [u8])> {
    let path = if path == "/index.html" { "/" } else { path };
    ASSETS.iter().find(|(p, _, _)| *p == path).map(|(_, t, b)| (*t, *b))
}
