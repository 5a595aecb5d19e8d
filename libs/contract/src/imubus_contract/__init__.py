"""The one library every imubus service shares: keys, messages, codec, session set-up."""
