//! mobiscan's deterministic control process (filled in by the rt-control issue).
