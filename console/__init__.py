"""The test conductor's live console (`vstb console`): a Textual app on the gateway's zenoh interface."""
