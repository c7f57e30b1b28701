//! A shared result cache on S3-compatible storage (`--cache s3://bucket/prefix`), through
//! the `object_store` crate. Layout under the prefix:
//! - `objects/<blake3 hex>.<ext>`: an output's bytes, named by their hash, as in the store;
//! - `keys/<stage key hex>.json`: what a stage run under that key produced (its outputs'
//!   hashes, rows, bytes and media types, and its summary lines).
//!
//! Nothing from the cache is trusted: an object must hash to its name or it is refused
//! (and the stage runs here); a key record whose objects are missing is a miss; a cache
//! that cannot be reached is a warning and a local run. Credentials come from the usual
//! AWS variables (AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, AWS_REGION, AWS_ENDPOINT_URL,
//! AWS_ALLOW_HTTP) and are never printed.

use std::sync::Arc;
use std::time::Duration;

use object_store::aws::AmazonS3Builder;
use object_store::path::Path as ObjectPath;
use object_store::{BackoffConfig, ClientOptions, ObjectStore, PutPayload, RetryConfig};

use crate::digest::{Content, Digest, StageKey};
use crate::lock::LockedOutput;
use crate::store::Store;

#[derive(Debug, thiserror::Error)]
pub enum CacheError {
    #[error("--cache {0}: expected s3://bucket[/prefix]")]
    Url(String),
    #[error("cache {url}: {message}")]
    Unreachable { url: String, message: String },
    #[error("cache {url}: object {name} does not hash to its name; refused")]
    Corrupt { url: String, name: String },
    #[error("cache {url}: key record {name} is not a wheelrail record: {message}")]
    BadRecord { url: String, name: String, message: String },
    #[error("local store: {0}")]
    Local(String),
}

pub use crate::store::KeyRecord;

/// The outcome of looking a key up.
pub enum Lookup {
    /// Every output fetched, verified and put in the local store.
    Hit(KeyRecord),
    /// No record, or a record whose objects are not all there.
    Miss,
}

pub struct Cache {
    /// Objects found corrupt in this run: uploaded again, not skipped as present.
    corrupt: std::sync::Mutex<Vec<String>>,
    url: String,
    store: Arc<dyn ObjectStore>,
    prefix: String,
    runtime: tokio::runtime::Runtime,
}

impl Cache {
    pub fn open(url: &str) -> Result<Cache, CacheError> {
        let rest = url.strip_prefix("s3://").ok_or_else(|| CacheError::Url(url.to_owned()))?;
        let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
        if bucket.is_empty() {
            return Err(CacheError::Url(url.to_owned()));
        }
        // a cache that does not answer must cost seconds, not minutes
        let retry = RetryConfig {
            backoff: BackoffConfig {
                init_backoff: Duration::from_millis(50),
                max_backoff: Duration::from_millis(200),
                base: 2.0,
            },
            max_retries: 1,
            retry_timeout: Duration::from_secs(3),
        };
        // client options replace the environment's, so AWS_ALLOW_HTTP is read here
        let allow_http = std::env::var("AWS_ALLOW_HTTP").is_ok_and(|v| v.eq_ignore_ascii_case("true") || v == "1");
        let options = ClientOptions::new()
            .with_allow_http(allow_http)
            .with_connect_timeout(Duration::from_secs(2))
            .with_timeout(Duration::from_secs(20));
        let mut builder = AmazonS3Builder::from_env()
            .with_bucket_name(bucket)
            .with_retry(retry)
            .with_client_options(options);
        if std::env::var_os("AWS_REGION").is_none() && std::env::var_os("AWS_DEFAULT_REGION").is_none() {
            builder = builder.with_region("us-east-1");
        }
        let store = builder.build().map_err(|e| CacheError::Unreachable {
            url: url.to_owned(),
            message: e.to_string(),
        })?;
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| CacheError::Local(e.to_string()))?;
        Ok(Cache {
            corrupt: std::sync::Mutex::new(Vec::new()),
            url: url.to_owned(),
            store: Arc::new(store),
            prefix: prefix.trim_matches('/').to_owned(),
            runtime,
        })
    }

    pub fn url(&self) -> &str {
        &self.url
    }

    fn path(&self, name: &str) -> ObjectPath {
        if self.prefix.is_empty() {
            ObjectPath::from(name)
        } else {
            ObjectPath::from(format!("{}/{name}", self.prefix))
        }
    }

    fn unreachable(&self, e: impl std::fmt::Display) -> CacheError {
        CacheError::Unreachable {
            url: self.url.clone(),
            message: e.to_string(),
        }
    }

    /// The bytes under `name`, None where there is nothing.
    fn get(&self, name: &str) -> Result<Option<Vec<u8>>, CacheError> {
        let path = self.path(name);
        self.runtime.block_on(async {
            match self.store.get(&path).await {
                Ok(r) => r.bytes().await.map(|b| Some(b.to_vec())).map_err(|e| self.unreachable(e)),
                Err(object_store::Error::NotFound { .. }) => Ok(None),
                Err(e) => Err(self.unreachable(e)),
            }
        })
    }

    fn exists(&self, name: &str) -> Result<bool, CacheError> {
        let path = self.path(name);
        self.runtime.block_on(async {
            match self.store.head(&path).await {
                Ok(_) => Ok(true),
                Err(object_store::Error::NotFound { .. }) => Ok(false),
                Err(e) => Err(self.unreachable(e)),
            }
        })
    }

    fn put(&self, name: &str, bytes: Vec<u8>) -> Result<(), CacheError> {
        let path = self.path(name);
        self.runtime
            .block_on(self.store.put(&path, PutPayload::from(bytes)))
            .map(|_| ())
            .map_err(|e| self.unreachable(e))
    }

    fn object_name(o: &LockedOutput) -> String {
        format!("objects/{}.{}", o.hash.hex(), o.extension())
    }

    fn key_name(key: &Digest<StageKey>) -> String {
        format!("keys/{}.json", key.hex())
    }

    /// Fetches one output into the local store, verified against its name. Ok(false)
    /// when the cache does not have it.
    pub fn fetch(&self, o: &LockedOutput, store: &Store) -> Result<bool, CacheError> {
        let name = Self::object_name(o);
        let Some(bytes) = self.get(&name)? else { return Ok(false) };
        if Digest::<Content>::of_bytes(&bytes) != o.hash || bytes.len() as u64 != o.bytes {
            if let Ok(mut c) = self.corrupt.lock() {
                c.push(name.clone());
            }
            return Err(CacheError::Corrupt {
                url: self.url.clone(),
                name,
            });
        }
        store.put(&bytes, o.extension()).map_err(|e| CacheError::Local(e.to_string()))?;
        Ok(true)
    }

    /// Looks a stage's key up; on a hit every output is in the local store.
    pub fn lookup(&self, key: &Digest<StageKey>, store: &Store) -> Result<Lookup, CacheError> {
        let name = Self::key_name(key);
        let Some(bytes) = self.get(&name)? else { return Ok(Lookup::Miss) };
        let record: KeyRecord = serde_json::from_slice(&bytes).map_err(|e| CacheError::BadRecord {
            url: self.url.clone(),
            name: name.clone(),
            message: e.to_string(),
        })?;
        // made by another build: its bytes may differ from what this one makes
        if record.build != Some(crate::digest::this_build()) {
            return Ok(Lookup::Miss);
        }
        for o in record.outputs.values() {
            if !self.fetch(o, store)? {
                return Ok(Lookup::Miss);
            }
        }
        Ok(Lookup::Hit(record))
    }

    /// Every object under `dir/` of the prefix (`objects`, `keys`): its name relative to
    /// the prefix, its bytes and when it was last written.
    pub fn list(&self, dir: &str) -> Result<Vec<crate::gc::Entry>, CacheError> {
        use futures::TryStreamExt;
        let base = self.path(dir);
        let strip = if self.prefix.is_empty() {
            String::new()
        } else {
            format!("{}/", self.prefix)
        };
        let metas: Vec<object_store::ObjectMeta> = self
            .runtime
            .block_on(self.store.list(Some(&base)).try_collect())
            .map_err(|e| self.unreachable(e))?;
        Ok(metas
            .into_iter()
            .map(|m| {
                let name = m.location.to_string();
                crate::gc::Entry {
                    name: name.strip_prefix(&strip).unwrap_or(&name).to_owned(),
                    bytes: m.size,
                    written: std::time::SystemTime::from(m.last_modified),
                }
            })
            .collect())
    }

    /// Deletes the named objects (names relative to the prefix), many requests at once.
    pub fn delete(&self, names: &[String]) -> Result<usize, CacheError> {
        use futures::{StreamExt, TryStreamExt};
        let paths: Vec<object_store::Result<ObjectPath>> = names.iter().map(|n| Ok(self.path(n))).collect();
        let deleted: Vec<ObjectPath> = self
            .runtime
            .block_on(self.store.delete_stream(futures::stream::iter(paths).boxed()).try_collect())
            .map_err(|e| self.unreachable(e))?;
        Ok(deleted.len())
    }

    /// The record of a key when the cache holds it and every object it names, without
    /// fetching anything (`run -n`).
    pub fn peek(&self, key: &Digest<StageKey>) -> Result<Option<KeyRecord>, CacheError> {
        let name = Self::key_name(key);
        let Some(bytes) = self.get(&name)? else { return Ok(None) };
        let Ok(record) = serde_json::from_slice::<KeyRecord>(&bytes) else {
            return Ok(None);
        };
        for o in record.outputs.values() {
            if !self.exists(&Self::object_name(o))? {
                return Ok(None);
            }
        }
        Ok(Some(record))
    }

    /// Uploads a stage's outputs (those the cache lacks) and then its key record, so
    /// that a record never names an object that is not there yet.
    pub fn publish(&self, key: &Digest<StageKey>, record: &KeyRecord, store: &Store) -> Result<usize, CacheError> {
        let mut uploaded = 0;
        for o in record.outputs.values() {
            let name = Self::object_name(o);
            let known_corrupt = self.corrupt.lock().is_ok_and(|c| c.contains(&name));
            if !known_corrupt && self.exists(&name)? {
                continue;
            }
            let path = store.object_path_with(&o.hash, o.extension());
            let bytes = std::fs::read(&path).map_err(|e| CacheError::Local(format!("{}: {e}", path.display())))?;
            if Digest::<Content>::of_bytes(&bytes) != o.hash {
                return Err(CacheError::Local(format!("{} is corrupt; not uploaded", path.display())));
            }
            self.put(&name, bytes)?;
            uploaded += 1;
        }
        let json = serde_json::to_vec_pretty(record).map_err(|e| CacheError::Local(e.to_string()))?;
        self.put(&Self::key_name(key), json)?;
        Ok(uploaded)
    }
}
