"""The review app: a local web page where the expert sorts predictions and draws hand labels.

- review.app        the Flask app, its JSON API and its guards; `serve` is `clvit review`
- review/templates  the page;  review/static  its script and style (plain files, no build step)
"""

from .app import (
    CSRF_HEADER,
    MAX_BODY_BYTES,
    accepted_host_names,
    create_app,
    is_loopback,
    make_server,
    page_config,
    serve,
)

__all__ = [
    "create_app",
    "make_server",
    "serve",
    "is_loopback",
    "accepted_host_names",
    "page_config",
    "MAX_BODY_BYTES",
    "CSRF_HEADER",
]
